# BenchMARL task formation_envs/bearing: the keyword arguments of TorchRLFormationEnv
# (bearing_v0.parallel_env's and local_reward; null: the default). Override on the
# command line, e.g. task.n_agents=8 task.conditions=hard
preset: null
n_agents: null
dim: null
max_steps: null
conditions: null
normalize_actions: true
# the bounded training reward (docs/theory.md §12); "cost" is the honest −dt·c_k
reward: log
reward_scale: null
divergence_cost: null
# β: each agent's reward mixes in its own share of the cost (0: the team reward)
local_reward: 0.0
