"""What each statement costs and what it says: the budgets a file adds up (analysis.budget),
the bounds that need no budget of their own, and the clipped-return wording
(analysis.statements, the certify table)."""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from pblrl_jax.analysis import budget, statements
from pblrl_jax.analysis.certify import _seed_certificate


@pytest.mark.unit
def test_joint_statements_count_every_statement_of_the_file():
    d, seeds, windows = 0.001, 3, 2
    held = budget.joint_statements(d, seeds, windows)
    by = {s["name"]: s for s in held}
    # Two steps (sample, Maurer) for each PAC-Bayes certificate, one per test-set bound.
    assert by["span_bound"]["budget"] == pytest.approx(2 * d * seeds * windows)
    assert by["posterior_bound"]["budget"] == pytest.approx(2 * d * seeds * windows)
    for name in ("test_bound_pk", "heldout_test_bound", "posterior_heldout_test_bound"):
        assert by[name]["budget"] == pytest.approx(d * seeds * windows)
    for name in ("bound_klinv_mc", "bound_klinv", "bound_sqrt"):
        assert by[name]["budget"] == 0 and by[name]["covered_by"] == "test_bound_pk"
    assert all(s["seeds"] == seeds and s["windows"] == windows for s in held)
    assert budget.joint_confidence(held) == pytest.approx(1 - 7 * d * seeds * windows)
    # --span off: no span statement; adaptive N: the loop's window bounds are no statements.
    off = budget.joint_statements(d, seeds, spans=False, adaptive=True)
    assert {s["name"] for s in off} == {"posterior_bound", "test_bound_pk", "heldout_test_bound",
                                        "posterior_heldout_test_bound", "bound_klinv_mc"}
    assert budget.joint_confidence(off) == pytest.approx(1 - 5 * d * seeds)
    assert budget.headline_confidence(d, seeds, windows) == pytest.approx(1 - 2 * d * 6)
    assert budget.joint_confidence(budget.joint_statements(0.1, 10)) == 0.0  # floored
    assert budget.headline_of("auto") == budget.headline_of([5, 10]) == "span_bound"
    assert budget.headline_of(None) == "posterior_bound"


FAMILY = SimpleNamespace(return_bounds=(0.0, 100.0), reward_range=None,
                         final_reward_range=None)


def _certificate(wc, kl_k, n, d, K, family=FAMILY, clipped=0.0):
    rng = np.random.default_rng(0)
    return _seed_certificate(
        family, n, 20, d, 4, K, seed=0, tasks_trained=2 * n, start=0, window_cost=wc,
        kl_k=np.float32(kl_k), kl_post=kl_k, post_costs=rng.uniform(size=(n, 4)),
        post_clipped=np.full((n, 4), clipped), task_params=np.zeros(n),
        h_pk=rng.uniform(size=20), h_post=rng.uniform(size=20), init=None)


@pytest.mark.unit
def test_covered_bounds_hold_wherever_test_bound_pk_does():
    """bound_klinv_mc (and, with a fixed N, bound_klinv and bound_sqrt) are at least
    test_bound_pk on every input: a kl-inverse from a start >= P_k's window cost with a radius
    >= test_bound_pk's, so they fail only where it fails (no budget of their own)."""
    for wc, kl_k, n, d, K in itertools.product((0.0, 0.05, 0.3, 0.8), (0.0, 0.5, 20.0),
                                               (3, 50, 400), (0.2, 0.01), (1, 800)):
        x = _certificate(wc, kl_k, n, d, K)
        assert x["bound_klinv_mc"] >= x["test_bound_pk"] - 1e-6
        if K == 1:
            assert x["bound_klinv"] >= x["test_bound_pk"] - 1e-6
            assert x["bound_sqrt"] >= x["bound_klinv"] - 1e-6
        if K > 1:  # the window-choice union is paid: looser than at K = 1
            one = _certificate(wc, kl_k, n, d, 1)
            assert x["test_bound_pk"] >= one["test_bound_pk"]
            assert x["bound_klinv_mc"] >= one["bound_klinv_mc"]


CLIPPED = SimpleNamespace(return_bounds=(-300.0, 0.0), reward_range=(-1.0, 0.0),
                          final_reward_range=None)


@pytest.mark.unit
def test_clipped_families_say_clipped_return():
    assert statements.return_clause(FAMILY, 0.5) == ""
    some = statements.return_clause(CLIPPED, 0.0123)
    assert "clipped into [-1, 0]" in some
    assert "1.23% of the certificate's steps were clipped" in some
    assert "no bound on the unclipped return follows" in some
    none = statements.return_clause(CLIPPED, 0.0)
    assert "no step" in none and "on the clipped return all the same" in none
    x = _certificate(0.3, 1.0, 50, 0.01, 1, family=CLIPPED, clipped=0.02)
    assert x["return_guarantee_clipped"] is True
    assert x["clipped_step_fraction"] == pytest.approx(0.02)
    s = statements.window_statement(x, CLIPPED, 0.98)
    assert "expected clipped return >=" in s and "no bound on the unclipped return" in s
    lunar = SimpleNamespace(return_bounds=(-1590.0, 1590.0), reward_range=(-5.0, 5.0),
                            final_reward_range=(-100.0, 100.0))
    assert "the last step's into [-100, 100]" in statements.return_clause(lunar, 0.1)
    plain = _certificate(0.3, 1.0, 50, 0.01, 1)
    assert plain["return_guarantee_clipped"] is False
    assert "expected return >=" in statements.window_statement(plain, FAMILY, 0.98)


@pytest.mark.unit
def test_the_table_says_clipped_and_sanity_check():
    """The certify table: the clipped return named in its column, held-out standard errors
    beside the means, mean<B explained as a sanity check; the joint sentence with budgets."""
    from pblrl_jax.commands.certify import format_certificate

    x = _certificate(0.3, 1.0, 50, 0.01, 1, family=CLIPPED, clipped=0.02)
    x.update(statement="S", statement_of="posterior_bound", statement_confidence=0.98)
    cert = dict(run_dir="r", last_meta_task=100, tasks_done=100, delta=0.01,
                posterior_samples_per_task=4, heldout_tasks=20, seeds=[x],
                joint_statements=budget.joint_statements(0.01, 1, spans=False),
                joint_headline_confidence=0.98)
    cert["joint_confidence"] = budget.joint_confidence(cert["joint_statements"])
    table = format_certificate(cert)
    assert "clipped_return_guarantee" in table and "a sanity check, not a test" in table
    assert f"{x['posterior_heldout_cost_se']:6.4f}" in table and "2.00%" in table
    assert "the headline holds at once with probability >= 0.98" in table
    assert "posterior_bound 0.02, test_bound_pk 0.01" in table
    assert f"at once with probability >= {1 - 5 * 0.01:g}" in table


@pytest.mark.slow
def test_a_clipped_family_certifies_the_clipped_return():
    """End to end on `test-bandit` with reward_cap 0.5 (every paying pull clipped to 0.5 inside
    the cost): the JSON says return_guarantee_clipped, the clipped fractions are those of the
    certificate's steps (about half pay), and the statement says no bound on the unclipped
    return follows."""
    import bandit_family
    from pblrl_jax.analysis.certify import certify
    from pblrl_jax.core.config import Config
    from pblrl_jax.core.loop import make_train
    from pblrl_jax.runs import experiment

    bandit_family.register()
    cfg = Config.create(env=bandit_family.NAME, env_kwargs={"reward_cap": 0.5}, horizon=1,
                        cost_episodes=1, finetune_episodes=1, episodes_per_update=1,
                        hidden=(4,), N=5)
    tr = make_train(cfg)
    res = experiment.run(cfg, n_seeds=2, n_tasks=20, trainer=tr)
    for x in certify(tr, res.state, n_tasks=20, samples_per_task=4, seed_groups=1):
        assert x["return_guarantee_clipped"] is True
        assert 0.3 < x["clipped_step_fraction"] < 0.7
        assert 0.3 < x["span_clipped_step_fraction"] < 0.7
        assert "expected clipped return >=" in x["statement"]
        assert "so no bound on the unclipped return follows" in x["statement"]
