"""Plot helpers: the default band is the 95% bootstrap interval of the mean over seeds; labels
name N only where the method reads it; the bound panels say what their axis holds."""

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pblrl_jax.core import intervals  # noqa: E402

from pblrl_jax.viz import plotting


def _band_edges(v, band):
    fig, ax = plt.subplots()
    x = np.arange(v.shape[1])
    plotting._band(ax, x, v, np.nanmean(v, axis=0), band, "C0")
    polys = ax.collections
    plt.close(fig)
    if not polys:
        return None
    verts = polys[0].get_paths()[0].vertices  # upper edge forward, lower edge back (or reverse)
    n = v.shape[1]
    a, b = verts[1:n + 1, 1], verts[n + 2:2 * n + 2, 1][::-1]
    return np.minimum(a, b), np.maximum(a, b)


def test_default_band_is_the_bootstrap_interval_of_the_mean():
    v = np.random.default_rng(0).normal(size=(6, 5))
    lo, hi = _band_edges(v, "ci95")
    ref_lo, ref_hi = intervals.mean_band(v)
    np.testing.assert_allclose(lo, ref_lo, rtol=1e-12)
    np.testing.assert_allclose(hi, ref_hi, rtol=1e-12)
    lo_s, hi_s = _band_edges(v, "std")
    np.testing.assert_allclose(hi_s - lo_s, 2 * v.std(axis=0), rtol=1e-12)
    assert _band_edges(v, "none") is None and _band_edges(v[:1], "ci95") is None
    assert plotting.BANDS[0] == "ci95"


def test_labels_name_n_only_for_methods_that_read_it():
    assert plotting._name("pblrl", {"method": "pblrl", "N": 25}) == "pblrl (N=25)"
    assert plotting._name("maml", {"method": "maml", "N": 25}) == "maml (N=25)"
    assert plotting._name("single_task", {"method": "single_task", "N": 25}) == "single_task"
    assert plotting._name("reptile", {"method": "reptile", "N": 25}) == "reptile"
    assert plotting._name("N=50", {"method": "pblrl", "N": 50}) == "N=50"


def test_bound_panels_say_the_square_root_form_can_exceed_one():
    assert "above 1" in plotting.BOUND_UNITS["bound_sqrt"]
    assert plotting.BOUND_UNITS["bound_klinv"] == "cost in [0, 1]"
    assert set(plotting.BOUND_UNITS) == {k for k, _ in plotting.BOUND_KEYS}


def test_each_directory_can_be_named(tmp_path):
    from pblrl_jax.runs import rundir

    for d in ("a/run", "b/group/x", "b/group/y"):
        os.makedirs(tmp_path / d)
        for f in (rundir.CONFIG_FILE, rundir.PROGRESS_FILE):
            (tmp_path / d / f).write_text("{}")
    dirs = [str(tmp_path / "a/run"), str(tmp_path / "b/group")]
    assert [lab for lab, _ in plotting._labels(dirs)] == ["run", "group/x", "group/y"]
    named = plotting._labels(dirs, ["tuned", "sweep"])
    assert [lab for lab, _ in named] == ["tuned", "sweep/x", "sweep/y"]
    assert [r for _, r in named] == [r for _, r in plotting._labels(dirs)]
    with pytest.raises(ValueError, match="one name per directory"):
        plotting._labels(dirs, ["only-one"])


@pytest.mark.unit
def test_a_groups_runs_are_in_value_order(tmp_path):
    """A sweep's runs in the legend by value (N=25, N=50, N=100), not in text order (N=100
    first); the text between the numbers still in text order."""
    from pblrl_jax.runs import rundir

    names = ["N=100", "N=25", "N=50", "beta=0.01", "beta=0.003", "beta=1e-4"]
    for d in names + ["maml/N=100", "maml/N=25"]:
        os.makedirs(tmp_path / "g" / d)
        for f in (rundir.CONFIG_FILE, rundir.PROGRESS_FILE):
            (tmp_path / "g" / d / f).write_text("{}")
    labels = [lab for lab, _ in plotting._labels([str(tmp_path / "g")])]
    assert labels == ["N=25", "N=50", "N=100", "beta=1e-4", "beta=0.003", "beta=0.01",
                      "maml/N=25", "maml/N=100"]
