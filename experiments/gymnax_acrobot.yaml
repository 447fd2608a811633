# gymnax Acrobot-v1 with sampled link masses (reward -1 per step until the goal: known range).
#   pblrl run experiments/gymnax_acrobot.yaml        # -> runs/gymnax_acrobot/{pblrl,...}
description: gymnax Acrobot-v1, link masses ~ U(0.5, 1.5)
env: gymnax/Acrobot-v1
task:
  link_mass_1: {uniform: [0.5, 1.5]}
  link_mass_2: {uniform: [0.5, 1.5]}
method: [pblrl, single_task, maml]
N: 10
horizon: 300
seeds: 4
tasks: 200
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
