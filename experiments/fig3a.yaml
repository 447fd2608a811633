# Figure 3(a) of the paper: CartPole-Mass (standard +1 per step reward, the cart mass varies
# per task), meta update every N = 50 tasks, PB-LRL against single-task and MAML.
# Task distribution: the paper writes m_c ~ N(mu_c, sigma_c) with mu_c = 0.5 for (a) and gives
# no sigma_c; the authors' code draws m_c = 1.0 + s * N(0, 1) with s = 0.5 for (a), 1.0 for (b).
# We use the authors' reading: mean = 1.0, std = 0.5 here (std = 1.0 in fig3b.yaml), the mass
# clipped below at min_mass = 0.1 kg. The paper's reading would be env_kwargs {mean: 0.5, std: ?}.
#   pblrl run experiments/fig3a.yaml                      # -> runs/fig3a/{pblrl,single_task,maml}
description: Fig. 3(a) CartPole-Mass m_c = 1.0 + 0.5 N(0,1) (authors' code), N=50
env: cartpole-mass
env_kwargs: {mean: 1.0, std: 0.5, min_mass: 0.1}
method: [pblrl, single_task, maml]
N: 50
seeds: 10
tasks: 2000
horizon: 300
episodes: {cost: 10, finetune: 10}
chunk: 50
checkpoint_every: 100
# The kernels docs/RESULTS.md's figures of this setting were made with (compare_methods.py runs
# it), pinned so that a rerun reproduces them; without this line the default, closed, is faster
# (its learning matches within seed noise: docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
