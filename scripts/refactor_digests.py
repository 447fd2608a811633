"""SHA-256 digests of small runs, to show that a refactor changed no result bit.

    python scripts/refactor_digests.py > before.txt
    # ... move, split, edit ...
    python scripts/refactor_digests.py > after.txt && diff before.txt after.txt

Each case is a short run of one family (CartPole-Goal, LunarLander-Goal, Swimmer-Vel on MuJoCo
C, MAML and single-task) through the Python API, plus the paper protocol's shape (N = 50, two
seed groups) through `pblrl run` in a subprocess; a digest covers every metric array's bytes,
dtype and shape, in name order, and the final loop state's leaves. Runs in about a minute or two
on 2 cores (most of it compiling).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import tempfile

import jax
import numpy as np

CASES = {
    "cartpole-pblrl": dict(env="cartpole-goal", env_kwargs={"s": 0.1}, method="pblrl", N=2,
                           horizon=30, cost_episodes=2, finetune_episodes=2),
    "cartpole-maml": dict(env="cartpole-goal", env_kwargs={"s": 0.1}, method="maml", N=2,
                          horizon=30, cost_episodes=2, finetune_episodes=2),
    "cartpole-single": dict(env="cartpole-mass", method="single_task", N=2, horizon=30,
                            cost_episodes=2, finetune_episodes=2),
    "lunar-pblrl": dict(env="lunarlander-goal", method="pblrl", N=2, horizon=40,
                        cost_episodes=2, finetune_episodes=2),
    "swimmer-c-pblrl": dict(env="swimmer-vel", env_kwargs={"backend": "mujoco"}, method="pblrl",
                            N=2, horizon=20, cost_episodes=2, finetune_episodes=2),
}


def digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.asarray(arrays[k])
        h.update(f"{k}:{a.dtype}:{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def api_cases() -> None:
    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config

    for name, kw in CASES.items():
        res = experiment.run(Config(**kw), n_seeds=2, n_tasks=4, chunk_size=2)
        leaves = {str(i): np.asarray(x) for i, x in enumerate(jax.tree.leaves(
            jax.tree.map(lambda v: jax.random.key_data(v)
                         if jax.dtypes.issubdtype(v.dtype, jax.dtypes.prng_key) else v,
                         res.state)))}
        print(f"{name:18s} metrics {digest(res.metrics)} state {digest(leaves)}")


def cli_case() -> None:
    import yaml

    with tempfile.TemporaryDirectory() as d:
        cfg = dict(env="cartpole-goal", env_kwargs={"s": 0.1}, method="pblrl", N=50, seeds=4,
                   tasks=100, chunk=50, horizon=30, seed_groups=2,
                   episodes={"cost": 2, "finetune": 2})
        path = os.path.join(d, "protocol.yaml")
        with open(path, "w") as f:
            yaml.safe_dump(cfg, f)
        out = os.path.join(d, "run")
        subprocess.run([sys.executable, "-m", "pblrl_jax.cli", "run", path, "--out", out,
                        "--quiet", "--no-plot"], check=True)
        from numpy import load

        arrays = {}
        for f in sorted(os.listdir(os.path.join(out, "metrics"))):
            if f.endswith(".npz"):
                with load(os.path.join(out, "metrics", f)) as z:
                    arrays.update({f"{f}/{k}": z[k] for k in z.files})
        print(f"{'protocol-cli':18s} metrics {digest(arrays)}")


if __name__ == "__main__":
    api_cases()
    cli_case()
