"""Coverage where the truth is known: each printed statement fails no more often than its
budget says.

On `test-bandit` (tests/analysis/bandit_family.py) every distribution over policies has
expected cost C_D(Q) = 1 - m exactly, while a distribution learned from a window favours the
arm that window's tasks paid for (its cost there is below 1 - m): what PAC-Bayes must cover.
Every seed of a run is an independent replication of the whole pipeline (its own tasks,
training, certificate and held-out streams), so one vmapped run of S seeds, trained and
certified with spans, gives S trials of every statement. A statement fails where the truth
lies above its bound; a one-sided binomial test refuses "failure rate <= budget" at level
ALPHA. Each test prints the empirical failure rate beside the budget (pytest -s).

The sample-convergence step alone is nearly tight for Bernoulli costs at small counts (the
kl-Chernoff bound is exact at zero successes), so it is tested apart, on J independent samples
through `certify.span_bound` itself: there a union paid at delta instead of delta / J fails
the test. The span candidates' own samples are nested (a shorter span is a suffix of a longer
one), so their failures nearly coincide and the union over them is loose: a delta-for-delta/J
slip is invisible through them (the slow test measures both).
"""

import numpy as np
import pytest
from scipy.stats import binomtest

import bandit_family
from pblrl_jax.analysis import budget
from pblrl_jax.analysis.certify import certify, span_bound
from pblrl_jax.core.config import Config
from pblrl_jax.core.loop import make_train
from pblrl_jax.runs import experiment

ALPHA = 1e-3  # level of the one-sided binomial test (per statement)
M_PAY, W_SPREAD = 0.5, 0.45  # the arms pay 0.5 +- 0.45 x, x ~ U(-1, 1): C_D(Q) = 0.5


def bandit_config(**kw) -> Config:
    bandit_family.register()
    base = dict(env=bandit_family.NAME, env_kwargs={"m": M_PAY, "w": W_SPREAD}, horizon=1,
                cost_episodes=1, finetune_episodes=1, episodes_per_update=1, hidden=(4,),
                N=5, beta=0.3, init_std=1.0)
    return Config.create(**dict(base, **kw))


def pipeline(cfg: Config, seeds: int, tasks: int, deltas, heldout: int = 50,
             samples: int = 10) -> list:
    """Train `seeds` seeds for `tasks` tasks and certify them (spans "auto") at each delta of
    `deltas`: a list of certificate lists."""
    tr = make_train(cfg)
    res = experiment.run(cfg, n_seeds=seeds, n_tasks=tasks, trainer=tr)
    return [certify(tr, res.state, n_tasks=heldout, delta=d, samples_per_task=samples,
                    seed_groups=1) for d in deltas]


def seed_failures(certs, truth: float) -> dict:
    """{statement: bool[S]} where the truth lies above the bound: every statement of
    `budget.SEED_STATEMENTS` a certificate holds, its headline, and the smaller of the span and
    posterior bounds (the old headline rule)."""
    out = {}
    for name, _, _ in budget.SEED_STATEMENTS:
        if name in certs[0]:
            out[name] = np.array([truth > c[name] for c in certs])
    # The headline fails exactly when some span candidate does (it is their minimum).
    out["span_bound"] = np.array([any(r["available"] and truth > r["bound"]
                                      for r in c["span_candidates"]) for c in certs])
    out["statement"] = np.array([truth > c[c["statement_of"]] for c in certs])
    out["min(span_bound, posterior_bound)"] = np.array(
        [truth > min(c["span_bound"], c["posterior_bound"]) for c in certs])
    return out


def seed_budgets(certs) -> dict:
    d = certs[0]["delta"]
    adaptive = certs[0]["window_choices"] > 1
    out = {name: k * d for name, k, _ in budget.seed_statements(True, adaptive)}
    out["statement"] = 1 - certs[0]["statement_confidence"]
    out["min(span_bound, posterior_bound)"] = 4 * d
    return out


def check(failures: dict, budgets: dict, label: str) -> dict:
    """Prints each statement's failure rate beside its budget; asserts the binomial test keeps
    "rate <= budget" for every one. Returns {name: (failures, trials, budget, p-value)}."""
    rows = {}
    for name, fails in failures.items():
        if not budgets.get(name):  # no budget of its own: check_covered's implication
            continue
        k, n, b = int(fails.sum()), fails.size, budgets[name]
        p = binomtest(k, n, min(b, 1.0), alternative="greater").pvalue if b < 1 else 1.0
        rows[name] = (k, n, b, p)
        print(f"{label}: {name:34s} failed {k:5d}/{n:5d} = {k / n:.4f}  budget {b:.4f}  "
              f"p = {p:.3g}")
    bad = {k: v for k, v in rows.items() if v[3] < ALPHA}
    assert not bad, f"{label}: failure rate above budget: {bad}"
    return rows


def check_covered(failures: dict, adaptive: bool) -> None:
    """The statements with no budget of their own fail only where the one covering them does
    (under adaptive N bound_klinv and bound_sqrt are diagnostics at delta, not statements:
    their failures are printed beside delta, unchecked)."""
    for name, _, cover in budget.seed_statements(True, adaptive):
        if cover is not None and name in failures:
            assert not np.any(failures[name] & ~failures[cover]), name
    for name in budget.ADAPTIVE_DIAGNOSTICS if adaptive else ():
        print(f"adaptive N: diagnostic {name} (at delta, not delta / K) failed "
              f"{failures[name].mean():.4f}")


def file_failures(certs, truth: float, group: int) -> tuple[dict, dict]:
    """--joint: the seeds in files of `group`, each seed's statements at the certificates'
    delta (= the file's requested delta / group). ({name: bool[files]}, {name: budget}) for
    "every statement of the file" (budget 1 - joint_confidence) and "every headline of the
    file" (1 - joint_headline_confidence)."""
    per_seed = seed_failures(certs, truth)
    d = certs[0]["delta"]
    stated = budget.joint_statements(d, group, adaptive=certs[0]["window_choices"] > 1)

    def by_file(fails):
        return fails[: len(fails) // group * group].reshape(-1, group).any(axis=1)

    every = by_file(np.any([per_seed[s["name"]] for s in stated], axis=0))
    heads = by_file(per_seed["statement"])
    names = (f"--joint file of {group}: every statement", f"--joint file of {group}: headlines")
    return ({names[0]: every, names[1]: heads},
            {names[0]: 1.0 - budget.joint_confidence(stated),
             names[1]: 1.0 - budget.headline_confidence(d, group)})


def run_coverage(cfg, seeds, tasks, plan, label):
    """The whole pipeline on `seeds` replications, certified at each (delta, group) of `plan`:
    every statement at delta, and --joint files of `group` seeds (requested delta group x
    delta). Asserts and prints every statement; returns the last certificates and rows."""
    truth = bandit_family.expected_cost(M_PAY)
    for (delta, group), certs in zip(plan, pipeline(cfg, seeds, tasks, [d for d, _ in plan])):
        tag = f"{label}, delta {delta:g}"
        fails = seed_failures(certs, truth)
        check_covered(fails, adaptive=certs[0]["window_choices"] > 1)
        rows = check(fails, seed_budgets(certs), tag)
        rows.update(check(*file_failures(certs, truth, group), tag))
    return certs, rows


def test_every_statement_covers_the_truth_fast():
    """400 replications at delta 0.05 per statement (fixed N = 5, 100 tasks, spans N..20N), read
    also as --joint files of 2 seeds (requested delta 0.1: every statement 0.7, headlines 0.2)."""
    certs, rows = run_coverage(bandit_config(), seeds=400, tasks=100, plan=[(0.05, 2)],
                               label="fixed N")
    # The learned distributions did favour their window's arm: their sample cost on the span
    # lies below the truth on average (what the KL term pays for).
    assert np.mean([c["span_sample_cost"] for c in certs]) < bandit_family.expected_cost(M_PAY)
    assert rows["statement"][2] == pytest.approx(0.1)
    assert rows["--joint file of 2: every statement"][2] == pytest.approx(0.7)
    assert rows["--joint file of 2: headlines"][2] == pytest.approx(0.2)


@pytest.mark.slow
def test_every_statement_covers_the_truth_full():
    """4000 replications at delta 0.2, fixed N and adaptive N (grow 1.5 from 5 in [5, 20]); at
    delta 0.025 read as --joint files of 4 (requested 0.1); and the spans' sample step alone,
    nested, at its exact truth C_S = 1 - m (w = 0: every task costs every theta the same)."""
    for label, cfg in (("fixed N", bandit_config()),
                       ("adaptive N", bandit_config(adaptive_n={"n_min": 5, "n_max": 20,
                                                                "n_init": 5, "grow": 1.5}))):
        run_coverage(cfg, seeds=4000, tasks=100, plan=[(0.2, 1), (0.025, 4)], label=label)
    m = 0.99  # mean cost 0.01: few failures, near the kl-Chernoff bound's tight end
    certs = pipeline(bandit_config(env_kwargs={"m": m, "w": 0.0}), 4000, 100, [0.2])[0]
    truth, J = 1.0 - m, len(certs[0]["span_candidates"])
    fails = np.array([any(truth > r["sample_bound"] for r in c["span_candidates"])
                      for c in certs])
    broken = np.array([any(truth > span_bound(r["sample_cost"], 0.0, r["tasks"], 50, 0.2, 1)[0]
                           for r in c["span_candidates"]) for c in certs])
    check({"span sample step (nested)": fails}, {"span sample step (nested)": 0.2}, "w = 0")
    print(f"w = 0: span sample step at delta instead of delta / {J}: failed "
          f"{int(broken.sum())}/{broken.size} = {broken.mean():.4f} (budget 0.2: a slip the "
          "nested spans cannot show)")


def _sample_step_failures(delta: float, J: int, accounting_j: int, tight_j: int, trials: int,
                          seed: int):
    """Failures of "every candidate's sample bound holds" over `trials` draws: J independent
    candidates, candidate j with m_j = n_j L Bernoulli costs of mean p_j, p_j set where the
    bound at delta / `tight_j` is tight from below ((1 - p_j)^m_j = 0.95 delta / tight_j: that
    bound fails at zero successes only, which has probability 0.95 delta / tight_j). The bound
    is `span_bound`'s S with `accounting_j` candidates in its union (J: the real one; 1: delta
    instead of delta / J)."""
    rng = np.random.default_rng(seed)
    L, ns = 50, [5 * k for k in (1, 2, 5, 10, 20)][:J]
    p = [1.0 - (0.95 * delta / tight_j) ** (1.0 / (n * L)) for n in ns]
    draws = np.stack([rng.binomial(n * L, pj, size=trials) for n, pj in zip(ns, p)])
    fails = np.zeros(trials, bool)
    for j, (n, pj) in enumerate(zip(ns, p)):
        for x in np.unique(draws[j]):
            if pj > span_bound(x / (n * L), 0.0, n, L, delta, accounting_j)[0]:
                fails |= draws[j] == x
    return fails


@pytest.mark.unit
def test_sample_step_union_is_paid_for():
    """The sample step alone, on J = 5 independent samples, where the kl-Chernoff bound is
    tight (it fails at zero successes, with probability exactly (1 - p)^m). Means set tight
    for delta / J: the real accounting fails on ~0.95 delta of the draws, under its budget
    delta. Means set tight for delta: the real accounting never fails, while a union left
    unpaid (each bound at delta) fails on ~1 - (1 - 0.95 delta)^J = 0.64 of them, and the same
    binomial test refuses it."""
    delta, J, trials = 0.2, 5, 4000
    good = _sample_step_failures(delta, J, J, J, trials, seed=0)
    check({"sample step, delta / J": good}, {"sample step, delta / J": delta}, "independent")
    assert good.mean() > 0.7 * delta  # nearly tight: a slip would show
    assert not _sample_step_failures(delta, J, J, 1, trials, seed=1).any()
    broken = _sample_step_failures(delta, J, 1, 1, trials, seed=1)
    with pytest.raises(AssertionError, match="failure rate above budget"):
        check({"sample step at delta (broken)": broken},
              {"sample step at delta (broken)": delta}, "independent")
    assert broken.mean() > 0.5
