#!/usr/bin/env python
"""Train a residual, passive or pure-RL formation controller with stable-baselines3 (PPO/SAC/TD3).

Usage::

    python train.py                        # the main job (below)
    python train.py --task bearing --conditions saturated --algo sac --mode pure \\
        --timesteps 300000 --seed 1 --out runs/my-run
    python train.py --resume runs/my-run   # continue a killed run from its last checkpoint
    python -m baselines.evaluate --task bearing --conditions saturated --policy runs/my-run

**Main job** (no arguments): residual PPO on the distance task (random starts) under the
"hard" benchmark condition, ``MAIN_TIMESTEPS`` agent-steps with each agent rewarded by its
own share of the cost (``LOCAL_REWARD``; about 3 minutes on an idle 2-core reference machine,
measured single-threaded, docs/training_speed.md), then the saved policy and the baseline are
evaluated on the same ``EVAL_EPISODES`` seeded episodes. It prints a verdict line and the run
directory; the full comparison table, learning curves and the model are in ``--out`` (default
``runs/<task>-<conditions>-<algo>-<mode>-seed<k>``). Without ``--out``, a finished run of the
same configuration there is reported instead of trained again, and another run there sends
this one to ``…-2``, ``…-3``; an explicit ``--out`` that already holds a run is refused unless
``--overwrite`` is given.

This script is a thin command line over the installed :mod:`formation_rl` package:

* :mod:`formation_rl.cli`: the arguments, their validation, ``--resume`` checks;
* :mod:`formation_rl.config`: :class:`~formation_rl.config.TrainConfig` and the constants;
* :mod:`formation_rl.algorithms`: the algorithm registry (defaults, ``--hp`` rules);
* :mod:`formation_rl.action_maps` / :mod:`formation_rl.wrappers`: residual, pure and passive
  actions (``--mode passive``: the residual limited by per-agent energy tanks,
  :mod:`formation_rl.tank`, docs/theory.md §8);
* :mod:`formation_rl.trainer`: routes (parameter sharing or ``--centralised``), seeding,
  checkpoints, the run;
* :mod:`formation_rl.runs`: the run directory (``run.json``, ``model.pt`` +
  ``vecnormalize.json``, ``checkpoints/``, ``curve.csv``, ``eval_curve.csv``, ``tb/``,
  ``evaluation.md``/``.csv``, ``learning_curve.png``);
* :mod:`formation_rl.evaluation`: learning-curve points and the final comparison;
* :mod:`formation_rl.policy`: a saved run as a policy (``baselines.evaluate --policy DIR``).

Progress: a tqdm bar on stderr; ``tensorboard --logdir runs/<name>/tb`` shows SB3's training
scalars and the ``eval/`` curve points. ``--resume DIR`` reloads the newest checkpoint and
continues the step count; only the steps since that checkpoint are lost. A run directory has
one writer (a second ``train.py`` into it is ``error: … is being written by another
process``), and nothing in it is unpickled (README, "What loading a run directory executes").
"""

from formation_rl.cli import main

if __name__ == "__main__":
    main()
