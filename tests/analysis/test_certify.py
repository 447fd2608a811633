"""Certificates: the posterior certificate of the learned distribution equals an independent
recomputation from its ingredients, on the very tasks of the window; vacuity is reported."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from pblrl_jax.runs import experiment
from pblrl_jax.analysis.certify import FIELDS, POSTERIOR_STREAM, SPAN_FIELDS, SPAN_STREAM, certify
from pblrl_jax.core.config import Config
from pblrl_jax.core.costs import trajectory_costs
from pblrl_jax.core.distributions import sample
from pblrl_jax.core.loop import make_train, seed_key
from pblrl_jax.core.rollout import rollout

TINY = Config(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=3,
              init_std=0.1)


@pytest.fixture(scope="module")
def run():
    tr = make_train(TINY)
    res = experiment.run(TINY, n_seeds=2, n_tasks=7, trainer=tr)
    return tr, res, certify(tr, res.state, n_tasks=50, batch=20, samples_per_task=4)


def kl_inv(q, c):
    """sup {p in [q, 1]: kl(q || p) <= c} by scipy's root finder (independent of bounds.py)."""
    def f(p):
        t1 = q * math.log(q / p) if q > 0 else 0.0
        t2 = (1 - q) * math.log((1 - q) / (1 - p)) if q < 1 else 0.0
        return t1 + t2 - c
    if f(1 - 1e-12) <= 0:
        return 1.0
    return brentq(f, max(q, 1e-12), 1 - 1e-12, xtol=1e-12)


def test_certificate_fields_and_training_bound(run):
    tr, res, certs = run
    m = res.metrics
    assert len(certs) == 2
    for i, cert in enumerate(certs):
        assert set(cert) == set(FIELDS) | set(SPAN_FIELDS)
        # The last window closed at task 6 (0-based 5): its recorded bound is reproduced.
        np.testing.assert_allclose(cert["window_cost"], m["window_cost"][i, 5], rtol=1e-5)
        np.testing.assert_allclose(cert["kl"], m["kl"][i, 5], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(cert["bound_klinv"], m["bound_klinv"][i, 5], rtol=1e-5)
        assert cert["bound_klinv"] <= cert["bound_sqrt"] and cert["bound_klinv"] <= cert["bound_klinv_mc"]
        assert 0 <= cert["heldout_cost"] <= cert["heldout_test_bound"] <= 1
        assert cert["heldout_below_bound_klinv"] == (cert["heldout_cost"] < cert["bound_klinv"])
        assert cert["tasks_trained"] == 7 and cert["window_tasks"] == 3
        assert cert["window_start"] == 3
        # P_k's test-set bound on its window, and it is tighter than its PAC-Bayes bound.
        q, n, d = cert["window_cost"], 3, cert["delta"]
        assert cert["test_bound_pk"] == pytest.approx(kl_inv(q, math.log(1 / d) / n), abs=2e-5)
        assert cert["test_bound_pk"] >= kl_inv(q, math.log(1 / d) / n) - 1e-6
        assert cert["test_bound_pk"] <= cert["bound_klinv"] + 1e-6


def test_recreated_window_tasks_are_the_ones_training_saw(run):
    _, res, certs = run
    for i, cert in enumerate(certs):
        a = cert["window_start"]
        np.testing.assert_array_equal(np.float32(cert["window_task_params"]),
                                      res.metrics["task_param"][i, a:a + 3])


def test_posterior_bound_equals_an_independent_recomputation(run):
    tr, res, certs = run
    state = res.state
    for i, cert in enumerate(certs):
        n, L, d = cert["window_tasks"], cert["posterior_samples_per_task"], cert["delta"]
        # KL(P_{k+1} || P0_k) in float64 numpy.
        p = jax.tree.map(lambda x: np.asarray(x[i], np.float64), state.method.dist)
        q = jax.tree.map(lambda x: np.asarray(x[i], np.float64), state.method.last_window.prior)
        kl = 0.5 * np.sum(q.log_var - p.log_var
                          + (np.exp(p.log_var) + (p.mu - q.mu) ** 2) / np.exp(q.log_var) - 1)
        assert cert["posterior_kl"] == pytest.approx(kl, rel=1e-4, abs=1e-5)
        # c_L from the documented streams: window task t, L fresh thetas of P_{k+1}.
        fam, pol, c = tr.family, tr.context.policy, tr.config
        root = jax.random.fold_in(seed_key(c.seed, i), POSTERIOR_STREAM)
        dist = jax.tree.map(lambda x: x[i], state.method.dist)
        loop_key = state.key[i]

        @jax.jit
        def one(t, k):
            params = fam.sample_params(jax.random.split(jax.random.fold_in(loop_key, t))[0])
            k_theta, k_roll = jax.random.split(k)
            theta, _ = sample(k_theta, dist)
            traj = rollout(k_roll, theta, fam.env, params, pol, c.cost_episodes, c.horizon)
            return jnp.mean(trajectory_costs(traj, fam))

        vals = [float(one(t, k)) for t in range(cert["window_start"], cert["window_start"] + n)
                for k in jax.random.split(jax.random.fold_in(root, t), L)]
        c_l = float(np.mean(vals))
        assert cert["posterior_window_cost"] == pytest.approx(c_l, abs=1e-5)
        s = kl_inv(c_l, math.log(1 / d) / (n * L))
        b = kl_inv(s, (kl + math.log(2 * math.sqrt(n) / d)) / n)
        assert cert["posterior_sample_bound"] == pytest.approx(s, abs=2e-5)
        assert cert["posterior_bound"] == pytest.approx(b, abs=5e-5)
        assert cert["posterior_bound"] >= b - 1e-6  # a certified upper end
        lo, hi = fam.return_bounds
        assert cert["posterior_return_guarantee"] == pytest.approx(
            lo + (1 - cert["posterior_bound"]) * (hi - lo), rel=1e-6)
        assert cert["posterior_heldout_below"] == (cert["posterior_heldout_cost"]
                                                   < cert["posterior_bound"])
        assert cert["posterior_confidence"] == pytest.approx(1 - 2 * d)


def test_vacuous_certificates_are_reported_as_such(run):
    tr, res, certs = run
    # Three tasks per window: the bound says nothing, and the certificate says so.
    for cert in certs:
        assert cert["posterior_bound"] >= 0.99 and cert["vacuous"]
        # With spans on, the statement is the span certificate, declared before any bound is
        # seen (never the smaller of the two, which would hold at 1 - 4 delta only); it says
        # VACUOUS exactly when the span certificate is.
        assert cert["statement_of"] == "span_bound"
        assert cert["statement_confidence"] == cert["span_confidence"] == 1 - 2 * cert["delta"]
        assert f"{cert['span_bound']:.4f}" in cert["statement"]
        assert f"probability >= {1 - 2 * cert['delta']:g}" in cert["statement"]
        assert ("VACUOUS" in cert["statement"]) == cert["span_vacuous"]
        assert cert["return_guarantee_clipped"] is False and "clipped" not in cert["statement"]
    # Below 0.99 but above the initial policy's cost is vacuous too. With --span off the
    # statement is the one-window certificate, whichever bound is smaller.
    again = certify(tr, res.state, n_tasks=10, samples_per_task=4, delta=0.999,
                    initial_cost=np.zeros(2), spans=None)
    for c in again:
        assert c["vacuous"] and c["statement_of"] == "posterior_bound"
        assert c["statement_confidence"] == c["posterior_confidence"]
        assert f"{c['posterior_bound']:.4f}" in c["statement"] and "VACUOUS" in c["statement"]


def test_heldout_is_deterministic_and_independent_of_batching(run):
    tr, res, _ = run
    a = certify(tr, res.state, n_tasks=30, batch=30, samples_per_task=2)
    b = certify(tr, res.state, n_tasks=30, batch=30, samples_per_task=2)
    assert a == b
    c = certify(tr, res.state, n_tasks=30, batch=10, samples_per_task=2)
    np.testing.assert_allclose([x["heldout_cost"] for x in c], [x["heldout_cost"] for x in a],
                               rtol=1e-5)
    # The held-out means are estimates: their standard error (ddof 1) is std (ddof 0) /
    # sqrt(M - 1), and P_{k+1}'s is there too.
    for x in a:
        assert x["heldout_cost_se"] == pytest.approx(x["heldout_cost_std"] / math.sqrt(29),
                                                     rel=1e-5)
        assert 0 <= x["posterior_heldout_cost_se"] <= 0.5 / math.sqrt(29)


def test_certify_errors(run):
    tr, res, _ = run
    with pytest.raises(ValueError, match="--delta=1.5"):
        certify(tr, res.state, n_tasks=10, delta=1.5)
    with pytest.raises(ValueError, match="--tasks=0"):
        certify(tr, res.state, n_tasks=0)
    with pytest.raises(ValueError, match="--samples=0"):
        certify(tr, res.state, n_tasks=10, samples_per_task=0)


# Span certificates: the last n tasks against the prior in force before them.


@pytest.fixture(scope="module")
def prefixes(run):
    """Independent runs of the first j tasks (chunks of 1 task): the prior in force at task j
    is their state's prior, computed without the ring."""
    tr, _, _ = run
    return {j: experiment.run(TINY, n_seeds=2, n_tasks=j, trainer=tr, chunk_size=1).state
            for j in (1, 4)}


def _kl64(p, q):
    return 0.5 * np.sum(q.log_var - p.log_var
                        + (np.exp(p.log_var) + (p.mu - q.mu) ** 2) / np.exp(q.log_var) - 1)


def test_span_bound_equals_an_independent_float64_recomputation(run, prefixes):
    tr, res, certs = run
    state, fam, pol, c = res.state, tr.family, tr.context.policy, tr.config
    for i, cert in enumerate(certs):
        cands = cert["span_candidates"]
        assert [r["tasks"] for r in cands] == [3, 6]  # N, 2N (5N = 15 > 7 tasks)
        J, L, d = len(cands), cert["span_samples_per_task"], cert["delta"]
        E = cert["span_episodes_per_sample"]
        assert (L, E) == (50, 1) and cert["span_delta"] == pytest.approx(d / J)
        assert cert["span_confidence"] == pytest.approx(1 - 2 * d)
        q = jax.tree.map(lambda x: np.asarray(x[i], np.float64), state.method.dist)
        root = jax.random.fold_in(seed_key(c.seed, i), SPAN_STREAM)
        dist = jax.tree.map(lambda x: x[i], state.method.dist)

        @jax.jit
        @functools.partial(jax.vmap, in_axes=(None, 0))
        def one(t, k):
            params = fam.sample_params(jax.random.split(jax.random.fold_in(state.key[i], t))[0])
            k_theta, k_roll = jax.random.split(k)
            theta, _ = sample(k_theta, dist)
            traj = rollout(k_roll, theta, fam.env, params, pol, E, c.horizon)
            return jnp.mean(trajectory_costs(traj, fam))

        for r in cands:
            n, j = r["tasks"], 7 - r["tasks"]
            assert r["available"] and r["start"] == j and r["prior_start"] <= j
            p0 = jax.tree.map(lambda x: np.asarray(x[i], np.float64), prefixes[j].method.prior)
            kl = _kl64(q, p0)
            assert r["kl"] == pytest.approx(kl, rel=1e-9, abs=1e-9)
            vals = np.concatenate([np.asarray(one(t, jax.random.split(jax.random.fold_in(root, t), L)))
                                   for t in range(j, 7)])
            assert vals.shape == (n * L,)
            c_l = float(np.mean(vals))
            assert r["sample_cost"] == pytest.approx(c_l, abs=1e-6)
            s = kl_inv(c_l, math.log(J / d) / (n * L))
            b = kl_inv(s, (kl + math.log(2 * math.sqrt(n) * J / d)) / n)
            assert r["sample_bound"] == pytest.approx(s, abs=1e-7)
            assert r["bound"] == pytest.approx(b, abs=1e-7)
        best = min(cands, key=lambda r: r["bound"])
        assert cert["span_bound"] == best["bound"] and cert["span_tasks"] == best["tasks"]
        lo, hi = fam.return_bounds
        assert cert["span_return_guarantee"] == pytest.approx(lo + (1 - best["bound"]) * (hi - lo))
        assert cert["span_heldout_below"] == (cert["posterior_heldout_cost"] < best["bound"])
        # Three-task windows: the span says nothing either, and says so.
        assert cert["span_vacuous"] == (best["bound"] >= 0.99)


def test_span_prior_is_fixed_before_the_span(run, prefixes):
    """Changing the tasks inside a span (from task 4 on: another loop key) changes the learned
    distribution and the span's costs, never the prior in force at the span's start."""
    from pblrl_jax.analysis.certify import prior_entries, prior_in_force
    from pblrl_jax.core.config import traced

    tr, res, _ = run
    other = prefixes[4].replace(key=prefixes[4].key + 1)
    for _ in range(3):
        other, _ = tr.run_chunk(other, traced(TINY), 1)
    assert not np.array_equal(np.asarray(other.method.dist.mu), np.asarray(res.state.method.dist.mu))
    for i in range(2):
        a = prior_in_force(prior_entries(res.state.method, i, 7), 4)
        b = prior_in_force(prior_entries(other.method, i, 7), 4)
        assert a[0] == b[0] == 3
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[1], np.asarray(prefixes[4].method.prior.mu[i], np.float64))
        # The prior in force at the span's last task (6) is the one after task 6's meta update.
        assert not np.array_equal(prior_in_force(prior_entries(other.method, i, 7), 6)[1], a[1])


def test_span_union_counts_candidates_it_cannot_reach(run):
    """With the ring emptied (a run resumed from a checkpoint older than the ring), span 2N
    reaches before the oldest known prior: unavailable, but still one of the J = 2 the delta is
    split over; span N is the same as with the ring."""
    from pblrl_jax.core.methods.pblrl import empty_history_leaf

    tr, res, certs = run
    h = res.state.method.history
    empty = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.asarray(empty_history_leaf(jax.tree_util.keystr(p), np.asarray(x))), h)
    state = res.state.replace(method=res.state.method.replace(history=empty))
    again = certify(tr, state, n_tasks=50, batch=20, samples_per_task=4)
    for a, b in zip(again, certs):
        assert [r["available"] for r in a["span_candidates"]] == [True, False]
        assert a["span_delta"] == b["span_delta"] == pytest.approx(a["delta"] / 2)
        # Only span N's 3 tasks were evaluated there (no seed reaches 2N), and they cost what
        # they cost inside the full ring's 6-task evaluation.
        assert a["span_candidates"][0] == b["span_candidates"][0]
    # Declared by hand, a length that no seed can reach is refused before any rollout.
    with pytest.raises(ValueError, match=r"--span=3,6 is invalid: span 6 needs the prior in "
                                         r"force at task 1, but the oldest prior this run keeps "
                                         r"is from task 3 .*at most 4"):
        certify(tr, state, n_tasks=50, spans=[3, 6])


def test_span_candidates_are_declared_and_checked(run):
    from pblrl_jax.analysis.certify import span_candidates

    assert span_candidates(TINY, 7) == (3, 6)
    assert span_candidates(TINY, 2000) == (3, 6, 15, 30, 60)
    assert span_candidates(Config(N=50), 2000) == (50, 100, 250, 500, 1000)
    assert span_candidates(TINY, 7, [6, 2]) == (2, 6)
    for bad in ([0], [8], [3, 3], [2.5]):
        with pytest.raises(ValueError, match="--span=.* is invalid: allowed 'auto' or"):
            span_candidates(TINY, 7, bad)


def test_adaptive_n_certificate_pays_for_its_window_choice():
    """Adaptive N: the last closed window is chosen by the data, so the statements that read
    its tasks' recorded costs take delta / (n_max x reachable lengths): test_bound_pk, Maurer's
    step of posterior_bound, and both steps of bound_klinv_mc; spans are multiples of n_init,
    and a declared span out of reach stays an unavailable candidate (J unchanged)."""
    from pblrl_jax.analysis.certify import window_choices, window_lengths
    from pblrl_jax.core.methods.pblrl import empty_history_leaf

    cfg = Config.create(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1,
                        N=3, init_std=0.1,
                        adaptive_n={"n_min": 2, "n_max": 4, "n_init": 2, "grow": 2.0})
    assert window_lengths(cfg) == [2, 4] and window_choices(cfg) == 8
    # From n_init = 10: grown 20, 40, 80, 100 (the cap), shrunk from there 50, 25, 12, ...: the
    # set is closed under the rule and inside [n_min, n_max].
    lengths = window_lengths(Config.create(adaptive_n={"n_min": 10, "n_max": 100, "grow": 2.0}))
    assert {10, 20, 40, 80, 100, 50, 25, 12} <= set(lengths) and lengths == sorted(set(lengths))
    for n in lengths:
        assert 10 <= n <= 100
        assert min(math.ceil(n * 2.0), 100) in lengths and max(math.floor(n / 2.0), 10) in lengths
    assert window_choices(TINY) == 1
    tr = make_train(cfg)
    res = experiment.run(cfg, n_seeds=2, n_tasks=7, trainer=tr)
    certs = certify(tr, res.state, n_tasks=20, batch=20, samples_per_task=2)
    for cert in certs:
        n, d, K = cert["window_tasks"], cert["delta"], 8
        assert cert["window_choices"] == K
        b = kl_inv(cert["posterior_sample_bound"],
                   (cert["posterior_kl"] + math.log(2 * math.sqrt(n) * K / d)) / n)
        assert cert["posterior_bound"] == pytest.approx(b, abs=5e-5)
        assert cert["posterior_confidence"] == pytest.approx(1 - 2 * d)
        assert cert["test_bound_pk"] == pytest.approx(
            kl_inv(cert["window_cost"], math.log(K / d) / n), abs=2e-5)
        mc = kl_inv(kl_inv(cert["window_cost"], math.log(2 * K / d) / n),
                    (cert["kl"] + math.log(2 * math.sqrt(n) * K / d)) / n)
        assert cert["bound_klinv_mc"] == pytest.approx(mc, abs=5e-5)
        assert cert["bound_klinv_mc"] >= cert["test_bound_pk"] - 1e-6  # on its event
        assert [r["tasks"] for r in cert["span_candidates"]] == [2, 4]
    # A hand-declared span that no seed reaches is kept as an unavailable candidate under
    # adaptive N (the reach depends on the costs there), not refused: J stays 2.
    h = res.state.method.history
    empty = jax.tree_util.tree_map_with_path(
        lambda p, x: jnp.asarray(empty_history_leaf(jax.tree_util.keystr(p), np.asarray(x))), h)
    state = res.state.replace(method=res.state.method.replace(history=empty))
    far = 7 - min(int(s) for s in np.asarray(state.task_index - state.method.window.count
                                             - state.method.last_window.n)) + 1
    again = certify(tr, state, n_tasks=20, batch=20, samples_per_task=2, spans=[1, far])
    for cert in again:
        assert [r["tasks"] for r in cert["span_candidates"]] == [1, far]
        assert [r["available"] for r in cert["span_candidates"]] == [True, False]
        assert cert["span_delta"] == pytest.approx(cert["delta"] / 2)


def _closure_of_the_loops_rule(rule, block=1):
    """The window lengths reachable from n_init by `_next_window_length` itself, forced to grow
    (the cost rose: d = 1 > tol = 0) or to shrink (d = 0), run both ways JAX runs it: compiled
    (XLA: x / grow as x * (1 / grow)) and op by op on scalars (IEEE float32 division)."""
    from pblrl_jax.core.methods.pblrl import AdaptiveN, _next_window_length

    def step(a, cost):
        return _next_window_length(a, cost, jnp.float32(4.0), rule, block).n

    ways, seen, todo = (jax.jit(step), step), set(), [rule.n_init]
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen.add(n)
        for prev in (-1.0, 0.0):
            a = AdaptiveN(n=jnp.float32(n), cost_sq_sum=jnp.float32(0.0),
                          prev_cost=jnp.float32(prev), prev_var=jnp.float32(0.0),
                          have_prev=jnp.bool_(True))
            todo += [int(way(a, jnp.float32(0.0))) for way in ways]
    return sorted(seen)


@pytest.mark.parametrize("grow", [1.2, 1.5])
def test_window_choices_count_the_loops_own_rule(grow):
    """The union's count is an enumeration of the loop's rule, not a closure in other
    arithmetic: for grow 1.2 in [5, 200] from 10 the float64 closure lacked 7, 9, 11 (the
    loop's float32 reaches them) and held lengths the loop never reaches."""
    from pblrl_jax.analysis.certify import window_choices, window_lengths

    cfg = Config.create(adaptive_n={"n_min": 5, "n_max": 200, "n_init": 10, "grow": grow})
    want = _closure_of_the_loops_rule(cfg.options.adaptive_n)
    assert window_lengths(cfg) == want
    assert window_choices(cfg) == 200 * len(want)
    if grow == 1.2:
        assert {7, 9, 11} <= set(want) and len(want) == 100
    # Windows in whole blocks of parallel_tasks = 5 (n_min, n_max multiples of 5).
    blocked = Config.create(adaptive_n={"n_min": 5, "n_max": 200, "n_init": 10, "grow": grow},
                     parallel_tasks=5)
    got = window_lengths(blocked)
    assert got == _closure_of_the_loops_rule(blocked.options.adaptive_n, 5)
    assert all(n % 5 == 0 for n in got)


def test_window_lengths_cover_what_the_loop_recorded():
    """A run with grow 1.2 and z = 0 (a window grows whenever its cost rose): from 19 the loop's
    windows grow 23, 28, 34, 41, 50, 61, where a float64 closure of the rule goes 50 -> 60 and
    lacks 61. Every window length the loop recorded at a meta update is one that
    `window_lengths` counts."""
    from pblrl_jax.analysis.certify import window_lengths

    cfg = Config.create(horizon=10, cost_episodes=1, finetune_episodes=1, episodes_per_update=1,
                        hidden=(4,), init_std=0.5,
                        adaptive_n={"n_min": 19, "n_max": 70, "n_init": 19, "grow": 1.2,
                                    "z": 0.0})
    res = experiment.run(cfg, n_seeds=4, n_tasks=600)
    m = res.metrics
    seen = set(np.asarray(m["window_n"])[np.asarray(m["is_meta"])].astype(int).tolist())
    assert 61 in seen, seen
    assert seen <= set(window_lengths(cfg))


def test_span_settings_are_checked_before_any_rollout(run):
    tr, res, _ = run
    with pytest.raises(ValueError, match="--span-samples=0 must be an integer >= 1"):
        certify(tr, res.state, n_tasks=10, span_samples=0)
    with pytest.raises(ValueError, match="--span-episodes=0 must be an integer >= 1"):
        certify(tr, res.state, n_tasks=10, span_episodes=0)
    with pytest.raises(ValueError, match="--span=8 is invalid"):
        certify(tr, res.state, n_tasks=10, spans=[8])


def test_seed_groups_give_the_one_call_certificate(run):
    """Seeds evaluated in groups from threads (two here) give the certificate of one vmapped
    call over all seeds, field for field; a bad --seed-groups is one line."""
    from pblrl_jax.analysis import programs as certify_mod

    tr, res, certs = run
    one = certify(tr, res.state, n_tasks=50, batch=20, samples_per_task=4, seed_groups=1)
    two = certify(tr, res.state, n_tasks=50, batch=20, samples_per_task=4, seed_groups=2)
    assert one == two
    assert certify_mod.group_count(4, 6) == 3 and certify_mod.group_count(2, 7) == 1
    assert certify_mod.group_count(1, 10) == 1
    # A bad --seed-groups is refused before any rollout, as `pblrl run` refuses it (a G that
    # does not divide the seeds included); adaptive N's subsets take the largest divisor.
    with pytest.raises(ValueError, match=r"--seed-groups=0 is invalid: allowed an integer"):
        certify(tr, res.state, n_tasks=10, seed_groups=0)
    with pytest.raises(ValueError, match=r"--seed-groups=3 is invalid: allowed auto or a divisor"):
        certify(tr, res.state, n_tasks=10, seed_groups=3)
    # The span evaluation's "auto": one seed per call wherever the seeds are split at all.
    split = certify_mod.group_count("auto", 6) > 1
    assert certify_mod.span_seed_groups("auto", 6) == (6 if split else 1)
    assert certify_mod.span_seed_groups(4, 6) == 3
