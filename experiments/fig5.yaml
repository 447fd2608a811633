# Figure 5 of the paper: Swimmer-Vel (MuJoCo Swimmer on MJX, gymnasium Swimmer-v5 physics: RK4,
# timestep 0.01, 4 frames per step; target velocity v_goal ~ U(0.1, 0.2)), N = 25, 1000 tasks,
# PB-LRL against single-task and MAML. Horizon 300: the paper's "at most 300 steps per episode".
# Measured on 2 CPU cores: ~23 s per task at 10 seeds with RK4 (the full protocol ~6.4 h per
# method); `--set env_kwargs.backend=mujoco` steps the same RK4 physics with MuJoCo C on the host
# (~3.2 s per task, ~0.9 h per method; docs/SWIMMER.md), `--set env_kwargs.integrator=euler`
# is ~4x faster on MJX.
description: Fig. 5 Swimmer-Vel, N=25, 1000 tasks
env: swimmer-vel
env_kwargs: {v_min: 0.1, v_max: 0.2, integrator: rk4}
method: [pblrl, single_task, maml]
N: 25
seeds: 10
tasks: 1000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 5
checkpoint_every: 5
