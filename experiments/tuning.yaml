# The base of experiments/tune_baselines.py (equal tuning budgets for PB-LRL, single-task VPG
# and MAML): CartPole-Goal with our defaults; the script sets s, N, the method, the grid and
# the seeds. The kernels and seed groups are pinned to what the table in docs/RESULTS.md was
# made with (the reference kernels, one call per run), so a rerun reproduces it.
description: CartPole-Goal, tuning protocol (experiments/tune_baselines.py)
env: cartpole-goal
env_kwargs: {s: 0.1}
method: pblrl
N: 25
seeds: 10
tasks: 2000
chunk: 100
checkpoint_every: 500
kernels: reference
seed_groups: 1
