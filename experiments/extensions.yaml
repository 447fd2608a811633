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
# The kernels docs/RESULTS.md's figures from this file were made with, pinned so that a rerun
# reproduces them; without this line the default, closed, is faster (its learning matches within
# seed noise: docs/RESULTS.md, "Round 3, session 15").
kernels: fast
