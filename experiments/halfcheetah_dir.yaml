# HalfCheetah-Dir (MAML, PEARL; docs/LOCOMOTION.md): gymnasium's HalfCheetah-v5 physics (brax's
# model file edited to v5's), direction d in {-1, +1} with equal odds, reward
# d v_x - 0.05 |a|^2, horizon 200. PB-LRL against single-task and MAML at the same episode
# budget (10 cost + 10 fine-tuning episodes per task). Physics on MuJoCo C (`backend: mujoco`,
# the CPU path), each window's 25 tasks vmapped. On a GPU: `--set env_kwargs.backend=mjx`.
#   pblrl run experiments/halfcheetah_dir.yaml     # -> runs/halfcheetah_dir/{pblrl,single_task,maml}
description: HalfCheetah-Dir, d in {-1, +1}, N=25, 500 tasks
env: halfcheetah-dir
env_kwargs: {backend: mujoco}
method: [pblrl, single_task, maml]
N: 25
parallel_tasks: 25
seeds: 10
tasks: 500
horizon: 200
episodes: {cost: 10, finetune: 10}
chunk: 25
checkpoint_every: 25
