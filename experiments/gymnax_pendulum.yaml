# Any gymnax environment as a lifelong task family (envs/gymnax_family.py, docs/EXTENDING.md):
# Pendulum-v1 with sampled gravity and mass; the reward range is known (Pendulum's), so the
# cost is exact without clipping. All three methods, a small budget:
#   pblrl run experiments/gymnax_pendulum.yaml       # -> runs/gymnax_pendulum/{pblrl,...}
description: gymnax Pendulum-v1, g ~ N(10, 1) (>= 5), m ~ U(0.5, 1.5)
env: gymnax/Pendulum-v1
task:
  g: {normal: [10.0, 1.0], min: 5.0}
  m: {uniform: [0.5, 1.5]}
method: [pblrl, single_task, maml]
N: 10
horizon: 200
seeds: 4
tasks: 200
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
