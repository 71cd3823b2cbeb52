"""Residual, passive (energy-tank) and pure RL on the formation_envs tasks (stable-baselines3).

Modules (each one job): :mod:`~formation_rl.action_maps` (unit action → force),
:mod:`~formation_rl.baseline` (the passivity baseline u^base for an env config),
:mod:`~formation_rl.tank` (the energy tanks of ``mode="passive"``),
:mod:`~formation_rl.wrappers` (the three env forms), :mod:`~formation_rl.algorithms` (the
algorithm registry: stable-baselines3's own classes), :mod:`~formation_rl.config`
(``TrainConfig``), :mod:`~formation_rl.runs` (the run directory),
:mod:`~formation_rl.curves` (learning-curve logs and plot), :mod:`~formation_rl.evaluation`
(training's evaluations), :mod:`~formation_rl.policy` (a saved run as a policy),
:mod:`~formation_rl.stagger` (staggered episode starts), :mod:`~formation_rl.trainer` (one
run), :mod:`~formation_rl.cluster` (runs as Ray tasks), :mod:`~formation_rl.report` (the
benchmark page) and :mod:`~formation_rl.cli` (``train.py``).
Importing the package imports neither torch nor stable-baselines3.
"""
