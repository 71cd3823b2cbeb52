"""Hydra configs: ``task/formation_envs/<task>.yaml``, BenchMARL's task configs of the five
tasks (found by ``python -m benchmarl.run task=formation_envs/<task>``, see
``hydra_plugins/formation_envs_benchmarl``)."""
