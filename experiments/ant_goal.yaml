# Ant-Goal (ProMP, PEARL; docs/LOCOMOTION.md): gymnasium's Ant-v5 physics (brax's model file
# edited to v5's), goal uniform in the disk of radius 3, reward - ||(x, y) - goal||_1 -
# 0.1 |a|^2 - 5e-4 contact cost, no termination, horizon 200; the ant observes its own (x, y)
# (29 inputs; `observe_xy: false` gives Ant-v5's 27). PB-LRL against single-task and MAML at
# the same episode budget (10 cost + 10 fine-tuning episodes per task). Physics on MuJoCo C
# (`backend: mujoco`, the CPU path), each window's 25 tasks vmapped. On a GPU:
# `--set env_kwargs.backend=mjx`.
#   pblrl run experiments/ant_goal.yaml            # -> runs/ant_goal/{pblrl,single_task,maml}
description: Ant-Goal, goal ~ U(disk of radius 3), N=25, 200 tasks
env: ant-goal
env_kwargs: {radius: 3.0, backend: mujoco}
method: [pblrl, single_task, maml]
N: 25
parallel_tasks: 25
seeds: 10
tasks: 200
horizon: 200
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 25
