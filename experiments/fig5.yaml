# Figure 5 of the paper: Swimmer-Vel (gymnasium Swimmer-v5 physics: RK4, timestep 0.01, 4 frames
# per step; target velocity v_goal ~ U(0.1, 0.2)), N = 25, 1000 tasks, PB-LRL against
# single-task and MAML. Horizon 300: the paper's "at most 300 steps per episode".
# Physics on MuJoCo C (`backend: mujoco`, the CPU path) and each window's 25 tasks vmapped
# (`parallel_tasks: 25`: every method here reads its state only at window starts, so this is
# the sequential loop up to float rounding): ~2.1 s per task at 10 seeds on 2 CPU cores,
# ~36 min per method (docs/SWIMMER.md, "What a fresh run gives"). On a GPU use MJX:
# `--set env_kwargs.backend=mjx`.
description: Fig. 5 Swimmer-Vel, N=25, 1000 tasks
env: swimmer-vel
env_kwargs: {v_min: 0.1, v_max: 0.2, integrator: rk4, backend: mujoco}
method: [pblrl, single_task, maml]
N: 25
parallel_tasks: 25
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
