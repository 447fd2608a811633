"""Interval estimates over seeds: the mean and the interquartile mean (IQM) with 95%
percentile-bootstrap intervals, and the probability of improvement between two sets of runs.

The conventions are rliable's (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice") for one task family: the runs of a method are its seeds, resampled with
replacement (with one task family, rliable's stratified bootstrap is this plain bootstrap); the
IQM is the mean of the middle 50% (`scipy.stats.trim_mean(x, 0.25)`); the probability of
improvement of A over B is P(X_A > X_B) + P(X_A = X_B) / 2 over all pairs (the Mann-Whitney U
statistic over n_A n_B), with its interval from resampling each method's seeds on its own.
numpy only (scipy is not a run-time dependency); the tests compare with scipy. Resampling uses a
fixed numpy seed, so a report is reproducible.
"""

from __future__ import annotations

import warnings

import numpy as np

RESAMPLES = 10_000
SEED = 0


def iqm(x) -> float:
    """Interquartile mean of f[n]: the mean after cutting int(0.25 n) values from each end of
    the sorted sample (scipy.stats.trim_mean(x, 0.25))."""
    x = np.sort(np.asarray(x, np.float64).ravel())
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    x = np.sort(x, axis=1)
    cut = int(0.25 * x.shape[1])
    return x[:, cut:x.shape[1] - cut].mean(axis=1)


def _percentile_ci(stats: np.ndarray) -> list[float]:
    return [float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))]


def interval(x, resamples: int = RESAMPLES, seed: int = SEED) -> dict:
    """{"mean", "mean_ci95", "iqm", "iqm_ci95", "n"} of per-seed values f[n] (95% percentile
    bootstrap over the seeds; a single seed gives a zero-width interval)."""
    x = np.asarray(x, np.float64).ravel()
    if x.size == 0:
        raise ValueError("no values: an interval needs at least one seed")
    if x.size == 1:
        v = float(x[0])
        return {"mean": v, "mean_ci95": [v, v], "iqm": v, "iqm_ci95": [v, v], "n": 1}
    idx = np.random.default_rng(seed).integers(0, x.size, (resamples, x.size))
    boot = x[idx]
    return {"mean": float(x.mean()), "mean_ci95": _percentile_ci(boot.mean(axis=1)),
            "iqm": iqm(x), "iqm_ci95": _percentile_ci(_iqm_rows(boot)), "n": int(x.size)}


def mean_band(x, resamples: int = 2000, seed: int = SEED) -> tuple:
    """(lo f[T], hi f[T]): per column of f[S, T] (seeds x tasks), the 95% percentile-bootstrap
    interval of the mean over seeds, every column resampled with the same seed draws (a curve's
    band; 2000 resamples keep [resamples, T] small for long runs); NaN entries are left out of
    each resample's mean. One seed: lo = hi = x[0]."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"mean_band needs f[S, T] with S >= 1, got shape {x.shape}")
    if x.shape[0] == 1:
        return x[0].copy(), x[0].copy()
    idx = np.random.default_rng(seed).integers(0, x.shape[0], (resamples, x.shape[0]))
    # Mean of each resample as a weight matrix product: [B, S] counts @ [S, T].
    counts = np.zeros((resamples, x.shape[0]))
    np.add.at(counts, (np.arange(resamples)[:, None], idx), 1.0)
    # NaN (a seed without a value there: adaptive N's meta updates) is left out of the mean.
    with np.errstate(invalid="ignore", divide="ignore"):
        means = (counts @ np.nan_to_num(x)) / (counts @ np.isfinite(x).astype(np.float64))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column stays NaN
        lo, hi = np.nanpercentile(means, [2.5, 97.5], axis=0)
    return lo, hi


def probability_of_improvement(a, b, resamples: int = RESAMPLES, seed: int = SEED) -> dict:
    """{"p", "ci95"}: P(X_A > X_B) + P(X_A = X_B) / 2 over the pairs of per-seed values f[n_A],
    f[n_B], and its 95% percentile-bootstrap interval (each method's seeds resampled apart)."""
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    if a.size == 0 or b.size == 0:
        raise ValueError("probability of improvement needs at least one seed on each side")

    def poi(x, y):  # x f[..., n_A], y f[..., n_B]
        d = x[..., :, None] - y[..., None, :]
        return ((d > 0) + 0.5 * (d == 0)).mean(axis=(-2, -1))

    rng = np.random.default_rng(seed)
    ia = rng.integers(0, a.size, (resamples, a.size))
    ib = rng.integers(0, b.size, (resamples, b.size))
    return {"p": float(poi(a, b)), "ci95": _percentile_ci(poi(a[ia], b[ib]))}


def format_interval(d: dict, digits: int = 2) -> str:
    """"mean m [lo, hi], IQM q [lo, hi]" of an `interval` dict."""
    f = f"{{:.{digits}f}}"
    m, q = d["mean_ci95"], d["iqm_ci95"]
    return (f"mean {f.format(d['mean'])} [{f.format(m[0])}, {f.format(m[1])}], "
            f"IQM {f.format(d['iqm'])} [{f.format(q[0])}, {f.format(q[1])}]")
