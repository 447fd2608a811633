# Figure 6(c) of the paper: PB-LRL on Swimmer-Vel for different meta-update periods N (the
# caption repeats "LunarLander" for (c); the text says Swimmer). N in {25, 50, 100} as in
# fig6a; fig5's task setting (v_goal ~ U(0.1, 0.2), RK4 on MuJoCo C, 1000 tasks, horizon 300,
# 25 tasks vmapped: a divisor of every N here). ~36 min per N at 10 seeds on 2 CPU cores.
#   pblrl run experiments/fig6c.yaml             # -> runs/fig6c/N=25, N=50, N=100 (checkpointed)
# The N=25 run is fig5's PB-LRL run (same identity): `pblrl run` of one reuses nothing of the
# other, but their metrics are equal.
description: Fig. 6(c) Swimmer-Vel, PB-LRL for N in {25, 50, 100}
env: swimmer-vel
env_kwargs: {v_min: 0.1, v_max: 0.2, integrator: rk4, backend: mujoco}
method: pblrl
parallel_tasks: 25
sweep: {N: [25, 50, 100]}
seeds: 10
tasks: 1000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 25
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
