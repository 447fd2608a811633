# Figure 6(a) of the paper: PB-LRL on CartPole-Goal for different meta-update periods N.
# The caption does not give the goal spread; we use fig2a's s = 0.1.
# Each grid point runs into its own directory, one after another:
#   pblrl run experiments/fig6a.yaml             # -> runs/fig6a/N=25, N=50, N=100
#   pblrl plot runs/fig6a --out fig6a.png        # the three curves in one figure
# Or the whole grid x seeds in one jitted, vmapped call (N is a traced hyper-parameter):
#   pblrl sweep experiments/fig6a.yaml           # -> runs/fig6a-sweep/N=25, N=50, N=100
description: Fig. 6(a) CartPole-Goal s=0.1, PB-LRL for N in {25, 50, 100}
env: cartpole-goal
env_kwargs: {s: 0.1}
method: pblrl
sweep: {N: [25, 50, 100]}
seeds: 10
tasks: 2000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 50
checkpoint_every: 100
# Pinned like the other figure files (docs/RESULTS.md's Fig 6(a) rows come from extensions.yaml,
# made before the setting, i.e. with kernels: reference); without this line the default, closed,
# is faster (its learning matches within seed noise: docs/RESULTS.md, "The gradient's backward
# pass by hand").
kernels: fast
