"""Interval estimates over seeds against scipy, and `pblrl compare` on two run directories."""

import json

import numpy as np
import pytest
import scipy.stats

from pblrl_jax.core import intervals

from pblrl_jax.runs import metrics_store, rundir, experiment_file as yaml_config

from pblrl_jax import cli

pytestmark = pytest.mark.unit  # fast: nothing here compiles a run


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 10, 13])
def test_iqm_is_scipys_trim_mean(n):
    x = np.random.default_rng(n).normal(size=n) * 10
    assert intervals.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-12)


def test_bootstrap_intervals_match_scipys_percentile_bootstrap():
    x = np.random.default_rng(0).normal(50.0, 8.0, size=10)
    d = intervals.interval(x, resamples=20_000)
    ref = scipy.stats.bootstrap((x,), np.mean, n_resamples=20_000, method="percentile",
                                random_state=1).confidence_interval
    assert d["mean"] == pytest.approx(x.mean())
    # Two independent Monte-Carlo estimates of the same percentiles: within 3% of the width.
    width = ref.high - ref.low
    assert d["mean_ci95"][0] == pytest.approx(ref.low, abs=0.03 * width)
    assert d["mean_ci95"][1] == pytest.approx(ref.high, abs=0.03 * width)
    ref_q = scipy.stats.bootstrap((x,), lambda v, axis: scipy.stats.trim_mean(v, 0.25, axis=axis),
                                  n_resamples=20_000, method="percentile",
                                  random_state=1).confidence_interval
    wq = ref_q.high - ref_q.low
    assert d["iqm_ci95"][0] == pytest.approx(ref_q.low, abs=0.05 * wq)
    assert d["iqm_ci95"][1] == pytest.approx(ref_q.high, abs=0.05 * wq)
    assert d["mean_ci95"][0] < d["mean"] < d["mean_ci95"][1]
    assert intervals.interval(x) == intervals.interval(x)  # fixed seed: reproducible
    one = intervals.interval([3.0])
    assert one["mean_ci95"] == [3.0, 3.0] and one["n"] == 1
    with pytest.raises(ValueError, match="at least one seed"):
        intervals.interval([])


def test_probability_of_improvement_is_the_mann_whitney_statistic():
    rng = np.random.default_rng(3)
    a, b = rng.normal(1.0, 1.0, 7), np.round(rng.normal(0.0, 1.0, 9))
    b[0] = a[0]  # a tie counts one half
    u = scipy.stats.mannwhitneyu(a, b, alternative="two-sided").statistic
    d = intervals.probability_of_improvement(a, b)
    assert d["p"] == pytest.approx(u / (a.size * b.size), rel=1e-12)
    assert 0 <= d["ci95"][0] <= d["p"] <= d["ci95"][1] <= 1
    assert intervals.probability_of_improvement([2, 3], [0, 1])["p"] == 1.0
    assert intervals.probability_of_improvement([1], [1])["p"] == 0.5


def _fake_run(path, per_seed_return, tasks=8):
    """A finished run whose seed i returns per_seed_return[i] on every episode."""
    s = len(per_seed_return)
    spec = yaml_config.parse({"env": "cartpole-goal", "seeds": s, "tasks": tasks, "N": 2},
                             "<test>").runs[0]
    r = np.asarray(per_seed_return, np.float32)[:, None, None] * np.ones((s, tasks, 2), np.float32)
    metrics = {"cost_returns": r, "finetune_returns": r, "steps": np.ones((s, tasks), np.int32),
               "cost": np.zeros((s, tasks), np.float32)}
    metrics_store.write_finished_run(str(path), spec, metrics, 1.0, 0.5, "test")
    return str(path)


def test_compare_and_summary_intervals(tmp_path, capsys):
    a = _fake_run(tmp_path / "a", [10.0, 12.0, 14.0, 16.0])
    b = _fake_run(tmp_path / "b", [11.0, 9.0, 8.0])
    summary = rundir.read_json(rundir.RunPaths(a).summary)
    assert summary["return_all_mean"] == pytest.approx(13.0)
    assert summary["return_all_iqm"] == pytest.approx(13.0)  # int(0.25 * 4) = 1 cut each end
    lo, hi = summary["return_all_mean_ci95"]
    assert 10.0 <= lo < 13.0 < hi <= 16.0
    assert cli.main(["compare", a, b, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    m = d["measures"]["return_all"]
    # A's seeds beat B's in 11 of 12 pairs (10 < 11).
    assert m["probability_of_improvement"]["p"] == pytest.approx(11 / 12)
    assert m["a"]["n"] == 4 and m["b"]["n"] == 3
    assert cli.main(["compare", a, b]) == 0
    assert "P(A > B) = 0.92" in capsys.readouterr().out
    assert cli.main(["info", a]) == 0
    assert "IQM 13.00" in capsys.readouterr().out
    assert cli.main(["compare", a, str(tmp_path)]) == 2
    assert "is not a pblrl run directory" in capsys.readouterr().err


def test_mean_band_is_the_per_task_interval_of_the_mean():
    x = np.random.default_rng(3).normal(size=(7, 4))
    lo, hi = intervals.mean_band(x, resamples=500)
    for j in range(4):
        ref = intervals.interval(x[:, j], resamples=500)["mean_ci95"]
        assert lo[j] == pytest.approx(ref[0], rel=1e-12) and hi[j] == pytest.approx(ref[1], rel=1e-12)
    # scipy's percentile bootstrap of the mean agrees to resampling noise.
    from scipy.stats import bootstrap
    r = bootstrap((x[:, 0],), np.mean, n_resamples=20000, method="percentile",
                  random_state=np.random.default_rng(0)).confidence_interval
    assert lo[0] == pytest.approx(r.low, abs=0.1) and hi[0] == pytest.approx(r.high, abs=0.1)
    # NaN is left out; a single seed is a zero-width band; bad shapes are refused.
    y = x.copy()
    y[0, 1] = np.nan
    lo_n, _ = intervals.mean_band(y, resamples=500)
    assert np.isfinite(lo_n).all()
    one = intervals.mean_band(x[:1])
    assert np.array_equal(one[0], x[0]) and np.array_equal(one[1], x[0])
    with pytest.raises(ValueError, match="f\\[S, T\\]"):
        intervals.mean_band(np.zeros(3))
