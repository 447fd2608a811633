"""What one rollout step's policy costs on its own: a 300-step `lax.scan` whose body is the 2x32
tanh MLP forward and a softmax at L lanes (the loop's fine-tuning rollouts have L = 10 per seed
group of 5, its cost rollouts 50), against the same scan with a trivial body.

Each matmul is written three ways: `dot` (x @ W, what the policy does: XLA calls YNNPACK for it
on a CPU), `mulred` ((x[:, :, None] * W).sum(1), which XLA may fuse with the tanh) and
`unrolled` (the inner sum written out as adds). Best and median of R interleaved calls, in
microseconds per step, one JSON line per lane count:

    python benchmarks/mlp_step.py                 # L = 10 and 50
    python benchmarks/mlp_step.py --lanes 10 100 --repeats 50

The bare scan's time per step is the loop's own overhead; the rest is the MLP's arithmetic and
its kernels' calls, which is what the loop's sequential depth (1800 dependent steps per task)
multiplies.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

STEPS = 300


def _dot(x, w):
    return x @ w


def _mulred(x, w):
    return (x[:, :, None] * w[None]).sum(1)


def _unrolled(x, w):
    acc = x[:, 0:1] * w[0][None]
    for i in range(1, w.shape[0]):
        acc = acc + x[:, i:i + 1] * w[i][None]
    return acc


MATMULS = {"dot": _dot, "mulred": _mulred, "unrolled": _unrolled}


def _scan(matmul, params):
    (w1, b1), (w2, b2), (w3, b3) = params

    def step(x, _):
        h = jnp.tanh(matmul(x, w1) + b1)
        h = jnp.tanh(matmul(h, w2) + b2)
        logits = matmul(h, w3) + b3
        p = jax.nn.softmax(logits)
        # The next input depends on this step's output, as an env step's observation does.
        return x * 0.99 + 0.01 * jnp.concatenate([p, logits], axis=1), p[:, 0]

    return jax.jit(lambda x: jax.lax.scan(step, x, None, length=STEPS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lanes", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--repeats", type=int, default=30)
    a = ap.parse_args()
    k = jax.random.split(jax.random.key(0), 4)
    params = [(jax.random.normal(k[0], (4, 32)) * 0.5, jnp.zeros(32)),
              (jax.random.normal(k[1], (32, 32)) * 0.2, jnp.zeros(32)),
              (jax.random.normal(k[2], (32, 2)) * 0.2, jnp.zeros(2))]
    bare = jax.jit(lambda x: jax.lax.scan(lambda c, _: (c * 0.99 + 0.01, c[:, 0]), x, None,
                                          length=STEPS))
    for lanes in a.lanes:
        x0 = jax.random.normal(k[3], (lanes, 4))
        fns = {"bare_scan": bare, **{n: _scan(m, params) for n, m in MATMULS.items()}}
        for f in fns.values():
            jax.block_until_ready(f(x0))
        ts = {n: [] for n in fns}
        for _ in range(a.repeats):
            for n, f in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(x0))
                ts[n].append(time.perf_counter() - t0)
        ref = np.asarray(fns["dot"](x0)[1])
        print(json.dumps({
            "lanes": lanes, "steps": STEPS,
            **{f"{n}_us_per_step_min": round(1e6 * min(v) / STEPS, 3) for n, v in ts.items()},
            **{f"{n}_us_per_step_median": round(1e6 * float(np.median(v)) / STEPS, 3)
               for n, v in ts.items()},
            **{f"{n}_max_abs_diff_vs_dot": float(np.abs(np.asarray(fns[n](x0)[1]) - ref).max())
               for n in MATMULS if n != "dot"},
        }))


if __name__ == "__main__":
    main()
