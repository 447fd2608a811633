# Figure 6(c) of the paper: PB-LRL on Swimmer-Vel for different meta-update periods N (the
# caption repeats "LunarLander" for (c); the text says Swimmer). N in {25, 50, 100} as in
# fig6a; fig5's task setting (v_goal ~ U(0.1, 0.2), RK4, 1000 tasks, horizon 300).
# On 2 CPU cores RK4 costs ~30 s per task at 10 seeds (docs/SWIMMER.md), so the three runs
# take about a day; `--set env_kwargs.integrator=euler` is ~4x faster (not gymnasium's physics).
#   pblrl run experiments/fig6c.yaml             # -> runs/fig6c/N=25, N=50, N=100 (checkpointed)
# `pblrl sweep experiments/fig6c.yaml` also works (one call, 30 vmapped (N, seed) lanes), but a
# sweep is not checkpointed: for a run this long, prefer `pblrl run`.
description: Fig. 6(c) Swimmer-Vel, PB-LRL for N in {25, 50, 100}
env: swimmer-vel
env_kwargs: {v_min: 0.1, v_max: 0.2, integrator: rk4}
method: pblrl
sweep: {N: [25, 50, 100]}
seeds: 10
tasks: 1000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 5
checkpoint_every: 5
