"""Seconds of one part of `pblrl certify` on a run's latest checkpoint, at given call shapes.

    python benchmarks/certify_parts.py RUN span N TASKS_PER_CALL SEED_GROUPS [L]
    python benchmarks/certify_parts.py RUN heldout M TASKS_PER_CALL SEED_GROUPS

`span`: the last N tasks re-created, L (default 50) fresh thetas of the learned distribution on
each, one episode each (`certify._span_program` through `certify.by_groups`); `heldout`: the
held-out set of P_k on M tasks (`certify._programs`; certify calls the same executable for
P_{k+1}). Each is called twice; the first call includes compiling. Prints both times and the mean cost (which moves in the last
digits with the call shape: vectorisation width changes XLA's rounding).
Docs/RESULTS.md ("Span certificates", LunarLander) has the figures for Fig 4's run.
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.analysis import certify as C
from pblrl_jax.runs.start import load_checkpoint


def main(argv) -> None:
    if len(argv) < 5 or argv[1] not in ("span", "heldout"):
        raise SystemExit(__doc__)
    run, part = argv[0], argv[1]
    size, batch, groups = (int(v) for v in argv[2:5])
    spec, trainer, state, _ = load_checkpoint(run)
    ms = state.method
    sid = jnp.asarray(spec.seed_ids)
    t_end = int(np.asarray(state.task_index)[0])
    if part == "heldout":  # P_k's held-out costs (P_{k+1}'s are a second call of the same)
        prog, _ = C._programs(trainer, int(ms.last_window.n[0]), size, min(batch, size), 10)
        args = (sid, ms.last_window.dist)
    else:
        L = int(argv[5]) if len(argv) > 5 else C.SPAN_SAMPLES
        prog = C._span_program(trainer, size, L, batch, C.SPAN_EPISODES)
        args = (sid, state.key, jnp.full((sid.shape[0],), t_end - size, jnp.int32), ms.dist)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        out = jax.block_until_ready(C.by_groups(prog, groups, *args))
        times.append(time.perf_counter() - t0)
    mean = float(np.mean(np.asarray(jax.tree.leaves(out)[0])))
    print(f"{part} size={size} tasks_per_call={batch} seed_groups={groups} first={times[0]:.1f}s "
          f"second={times[1]:.1f}s mean_cost={mean:.6f}")


if __name__ == "__main__":
    main(sys.argv[1:])
