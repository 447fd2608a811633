# HalfCheetah-Vel (MAML, ProMP, PEARL; docs/LOCOMOTION.md): gymnasium's HalfCheetah-v5 physics
# (brax's model file edited to v5's, read from the installed brax), target velocity
# v_goal ~ U[0, 2], reward -|v_x - v_goal| - 0.05 |a|^2, horizon 200. PB-LRL against
# single-task and MAML at the same episode budget (10 cost + 10 fine-tuning episodes per task).
# Physics on MuJoCo C (`backend: mujoco`, the CPU path), each window's 25 tasks vmapped
# (`parallel_tasks: 25`). On a GPU use MJX: `--set env_kwargs.backend=mjx`.
#   pblrl run experiments/halfcheetah_vel.yaml     # -> runs/halfcheetah_vel/{pblrl,single_task,maml}
description: HalfCheetah-Vel, v_goal ~ U[0, 2], N=25, 500 tasks
env: halfcheetah-vel
env_kwargs: {v_min: 0.0, v_max: 2.0, backend: mujoco}
method: [pblrl, single_task, maml]
N: 25
parallel_tasks: 25
seeds: 10
tasks: 500
horizon: 200
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 25
