# gymnax SpaceInvaders-MinAtar with sampled enemy speeds (integer fields: draws are rounded).
# Its reward range is not known to us: declared as [0, 1] per step (one kill per step), and
# the cost clips each step's reward into it (exact in [0, 1] by construction).
#   pblrl run experiments/gymnax_spaceinvaders.yaml  # -> runs/gymnax_spaceinvaders/{pblrl,...}
description: gymnax SpaceInvaders-MinAtar, enemy move / shot intervals sampled
env: gymnax/SpaceInvaders-MinAtar
task:
  enemy_move_interval: {choice: [8, 10, 12, 14]}
  enemy_shot_interval: {uniform: [6, 14]}
reward_range: [0.0, 1.0]
method: [pblrl, single_task, maml]
N: 10
horizon: 300
seeds: 4
tasks: 200
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
