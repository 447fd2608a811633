# Ant-Dir (ProMP, PEARL; docs/LOCOMOTION.md): gymnasium's Ant-v5 physics (brax's model file
# edited to v5's: RK4, every geom colliding), direction on the circle, angle ~ U[0, 2 pi)
# (`forward_backward: true`: 0 or pi, MAML's), reward the velocity along it - 0.5 |a|^2 -
# 5e-4 contact cost + 1 while healthy, episodes end when the torso's z leaves [0.2, 1.0],
# horizon 200. PB-LRL against single-task and MAML at the same episode budget (10 cost + 10
# fine-tuning episodes per task). Physics on MuJoCo C (`backend: mujoco`, the CPU path), each
# window's 25 tasks vmapped. On a GPU: `--set env_kwargs.backend=mjx`.
#   pblrl run experiments/ant_dir.yaml             # -> runs/ant_dir/{pblrl,single_task,maml}
description: Ant-Dir, angle ~ U[0, 2 pi), N=25, 200 tasks
env: ant-dir
env_kwargs: {forward_backward: false, backend: mujoco}
method: [pblrl, single_task, maml]
N: 25
parallel_tasks: 25
seeds: 10
tasks: 200
horizon: 200
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 25
