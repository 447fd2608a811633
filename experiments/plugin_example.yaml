# A user's own method and task family from a plug-in module (docs/EXTENDING.md):
#   pblrl run experiments/plugin_example.yaml --seeds 2 --tasks 20 --out runs/plugin
plugins: [plugins/reptile_and_uniform_goals.py]
description: Reptile (a plug-in method) on CartPole-Goal with uniform goals (a plug-in family)
env: cartpole-goal-uniform
env_kwargs: {width: 0.5}
method: reptile
reptile_lr: 0.1
seeds: 4
tasks: 200
episodes: {cost: 10, finetune: 10}
