# BenchMARL task formation_envs/bearing: the keyword arguments of bearing_v0.parallel_env
# (null: the default). Override on the command line, e.g. task.n_agents=8 task.conditions=hard
preset: null
n_agents: null
dim: null
max_steps: null
conditions: null
normalize_actions: true
