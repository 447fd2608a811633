# The paper's stated hyper-parameters (pblrl_jax.core.config.PAPER): SGD with alpha = beta = 1e-4,
# lambda = 0.5, standard-normal default policy and prior, Algorithm 1's sum of the window's
# gradients, one VPG step per fine-tuning episode; CartPole-Goal s = 0.1, N = 50.
# With normalised costs these values barely move P in 40 meta updates (docs/DESIGN_CHOICES.md).
description: PB-LRL with the paper's exact hyper-parameters, CartPole-Goal s = 0.1, N = 50
preset: paper
env: cartpole-goal
env_kwargs: {s: 0.1}
method: pblrl
N: 50
seeds: 10
tasks: 2000
horizon: 300
episodes: {cost: 10, finetune: 10, per_update: 1}
chunk: 100
checkpoint_every: 100
# Pinned like the figure files, so that its runs compare with theirs; without this line the
# default, closed, is faster (its learning matches within seed noise: docs/RESULTS.md, "The
# gradient's backward pass by hand").
kernels: fast
