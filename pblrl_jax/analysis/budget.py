"""Failure budgets: what each statement of a certificate costs, and how they add up.

A statement "X <= b" fails with probability at most its budget. Per seed and window, at delta
(docs/GUARANTEES.md, "One accounting"):

- `span_bound` 2 delta (its sample step and Maurer's step, delta / J for each of J candidates),
- `posterior_bound` 2 delta (under adaptive N its Maurer step pays delta / K for each of the K
  windows the last closed one can be: `window_choices`),
- `test_bound_pk`, `heldout_test_bound`, `posterior_heldout_test_bound` delta each,
- `bound_klinv_mc` nothing of its own: it holds wherever `test_bound_pk` holds (it is a
  kl-inverse from a start >= P_k's window cost with a radius >= test_bound_pk's, at the same
  delta / K); with a fixed N so do `bound_klinv` and `bound_sqrt` (under adaptive N they are
  the loop's objective at delta, not statements).

The headline (`statement`) is one of them, fixed by the flags before any bound is computed
(`headline_of`): it costs its own budget and no choice. A file's statements hold together with
probability >= 1 - the sum of their budgets (`joint_statements`, `joint_confidence`).
"""

from __future__ import annotations

from pblrl_jax.core.methods.pblrl import reachable_window_lengths

# (name, budget in units of the statement delta, the statement whose event implies it or None)
SEED_STATEMENTS = (
    ("span_bound", 2, None),
    ("posterior_bound", 2, None),
    ("test_bound_pk", 1, None),
    ("heldout_test_bound", 1, None),
    ("posterior_heldout_test_bound", 1, None),
    ("bound_klinv_mc", 0, "test_bound_pk"),
    ("bound_klinv", 0, "test_bound_pk"),
    ("bound_sqrt", 0, "test_bound_pk"),
)
# Under adaptive N the loop's window bound is computed at delta, not delta / K: not covered.
ADAPTIVE_DIAGNOSTICS = ("bound_klinv", "bound_sqrt")


def adaptive_rule(config):
    """The run's adaptive window rule (`methods.pblrl.AdaptiveNConfig`), or None for a fixed N
    (or a method without the option)."""
    return getattr(config.options, "adaptive_n", None)


def window_lengths(config) -> list[int]:
    """The window lengths the adaptive-N rule can reach from n_init, in the loop's own
    arithmetic (`methods.pblrl.reachable_window_lengths`); [N] without adaptive N."""
    a = adaptive_rule(config)
    if a is None:
        return [int(config.N)]
    return list(reachable_window_lengths(a, config.parallel_tasks))


def window_choices(config) -> int:
    """How many windows "the last window closed by the run's end" can be, for the union bound
    that makes the one-window certificates sound under adaptive N (docs/GUARANTEES.md): its
    end e lies in (T - n_max, T] (the open window holds fewer than n_max tasks) and its length
    is one of `window_lengths`, so at most n_max * len(window_lengths) (start, length) pairs.
    1 for a fixed N: the window is then fixed by T alone."""
    a = adaptive_rule(config)
    if a is None:
        return 1
    return int(a.n_max) * len(window_lengths(config))


def headline_of(spans) -> str:
    """The bound a seed's `statement` states, fixed by the flags alone: the span certificate
    where spans are certified (`spans` not None), else the one-window posterior bound. Never
    the smaller of the two: that one holds at 1 - 4 delta only."""
    return "posterior_bound" if spans is None else "span_bound"


def seed_statements(spans: bool, adaptive: bool) -> list[tuple[str, int, str | None]]:
    """`SEED_STATEMENTS` that one seed's certificate holds: without spans no `span_bound`;
    under adaptive N no `bound_klinv` / `bound_sqrt` (diagnostics there)."""
    return [s for s in SEED_STATEMENTS
            if (spans or s[0] != "span_bound")
            and not (adaptive and s[0] in ADAPTIVE_DIAGNOSTICS)]


def joint_statements(delta: float, seeds: int, windows: int = 1, spans: bool = True,
                     adaptive: bool = False) -> list[dict]:
    """Every statement a certificate file holds, each as {name, seeds, windows, budget,
    covered_by}: `budget` = windows x seeds x (its multiple of delta), the probability that it
    fails for some seed of some window; `delta` each statement's (after --joint and --union
    divided it); `windows` the K windows of `--all --union` read together (1 otherwise)."""
    return [dict(name=name, seeds=seeds, windows=windows,
                 budget=float(windows * seeds * k * delta), covered_by=cover)
            for name, k, cover in seed_statements(spans, adaptive)]


def joint_confidence(statements: list[dict]) -> float:
    """1 - the sum of the statements' budgets (floored at 0): the probability that every one of
    them holds at once (a union bound)."""
    return max(0.0, 1.0 - sum(s["budget"] for s in statements))


def headline_confidence(delta: float, seeds: int, windows: int = 1) -> float:
    """The probability that the headline statements of `seeds` seeds and `windows` windows,
    each at `delta`, hold at once (each a 2 delta budget)."""
    return max(0.0, 1.0 - 2.0 * delta * seeds * windows)
