# The small default experiment (the README's first command):
#   pblrl run experiments/default.yaml          # -> runs/default, well under 2 minutes on 2 cores
# PB-LRL on CartPole-Goal (x_goal ~ N(0, 0.1^2)), a meta update every N = 10 tasks.
# Hyper-parameters not named here are Config's defaults (docs/CONFIG.md); `preset: paper`
# would switch to the paper's SGD with alpha = beta = 1e-4 instead.
description: small PB-LRL demo on CartPole-Goal (s = 0.1, N = 10)
env: cartpole-goal
env_kwargs: {s: 0.1}
method: pblrl
N: 10
seeds: 4
tasks: 200
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 20
