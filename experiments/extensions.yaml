# The paper's two open problems (Section 6), as options of PB-LRL (docs/EXTENSIONS.md):
# CartPole-Goal with the protocol's budget; experiments/extensions.py runs the whole table
# (fixed N in {25, 50, 100}, adaptive N, meta_steps in {1, 3, 10} at the best fixed N) for
# s = 0.1 and s = 0.5 and certifies each run's last window.
#   pblrl run experiments/extensions.yaml --set adaptive_n.n_max=100 --out runs/adaptive
#   pblrl run experiments/extensions.yaml --set meta_steps=3 --out runs/meta3
description: PB-LRL options on CartPole-Goal s=0.1 (adaptive N, importance-sampled meta steps)
env: cartpole-goal
env_kwargs: {s: 0.1}
method: pblrl
N: 50
seeds: 10
tasks: 2000
chunk: 100
checkpoint_every: 500
# Pinned like the figure files; docs/RESULTS.md's adaptive-N table from this file was made before
# the setting existed, i.e. with kernels: reference (set it here to rerun the table so). Without
# this line the default, closed, is faster (its learning matches within seed noise:
# docs/RESULTS.md, "The gradient's backward pass by hand").
kernels: fast
