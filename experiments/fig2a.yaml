# Figure 2(a) of the paper: CartPole-Goal, x_goal ~ N(0, 0.1^2), meta update every N = 25 tasks,
# PB-LRL against the single-task and MAML baselines (each runs into DIR/<method>).
#   pblrl run experiments/fig2a.yaml                      # -> runs/fig2a/{pblrl,single_task,maml}
#   pblrl run experiments/fig2a.yaml --set method=pblrl   # PB-LRL alone, into runs/fig2a
# 10 seeds x 2000 tasks, 10 cost + 10 fine-tuning episodes of at most 300 steps per task
# (the authors' code's reading of the paper's "10 episodes per task"). Hyper-parameters not
# named here are Config's defaults; add `preset: paper` for the paper's SGD, lr 1e-4.
description: Fig. 2(a) CartPole-Goal s=0.1, N=25
env: cartpole-goal
env_kwargs: {s: 0.1}
method: [pblrl, single_task, maml]
N: 25
seeds: 10
tasks: 2000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 50
checkpoint_every: 100
# The kernels docs/RESULTS.md's figures of this setting were made with (compare_methods.py runs
# it), pinned so that a rerun reproduces them; without this line the default, closed, is faster
# (its learning matches within seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
