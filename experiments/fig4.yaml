# Figure 4 of the paper: LunarLander-Goal (landing target x_goal ~ U(-1, 1) in observation units),
# N = 50, PB-LRL against single-task and MAML; the paper plots a +-0.1 std band:
#   pblrl plot runs/fig4 --out fig4.png --band 0.1std
# The authors' sparse reward (0 per step, -100 out of bounds, 100 exp(-|x - x_goal|) at
# touch-down-and-rest or crash); horizon 300, the paper's "at most 300 steps per episode".
# The port is our own JAX physics (docs/LUNARLANDER.md): it lands gymnasium's heuristic on 94%
# of 50 paired seeds against Box2D's 98% (mean return 250.0 vs 264.6).
description: Fig. 4 LunarLander-Goal, N=50
env: lunarlander-goal
env_kwargs: {goal_low: -1.0, goal_high: 1.0, reward: sparse}
method: [pblrl, single_task, maml]
N: 50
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
