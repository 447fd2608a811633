# Figure 6(b) of the paper: PB-LRL on LunarLander-Goal for different meta-update periods N.
# The paper names "three N cases" without listing them here; we use fig6a's {25, 50, 100}, and
# fig4's task setting (goal x ~ U(-1, 1), the authors' sparse reward, horizon 300).
#   pblrl run experiments/fig6b.yaml             # -> runs/fig6b/N=25, N=50, N=100
#   pblrl sweep experiments/fig6b.yaml           # the grid x seeds in one jitted, vmapped call
#   pblrl plot runs/fig6b --out fig6b.png
description: Fig. 6(b) LunarLander-Goal, PB-LRL for N in {25, 50, 100}
env: lunarlander-goal
env_kwargs: {goal_low: -1.0, goal_high: 1.0, reward: sparse}
method: pblrl
sweep: {N: [25, 50, 100]}
seeds: 10
tasks: 2000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 50
checkpoint_every: 100
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
