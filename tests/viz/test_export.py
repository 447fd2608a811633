"""pblrl_jax.viz.export and `pblrl export`: metrics as one tidy table, exactly."""

import os

import numpy as np
import pytest

pd = pytest.importorskip("pandas")

from pblrl_jax.runs import experiment, metrics_store  # noqa: E402

from pblrl_jax.viz import export

from pblrl_jax import cli
from pblrl_jax.core.config import Config  # noqa: E402

SMALL = dict(horizon=20, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=3)


@pytest.fixture(scope="module")
def group(tmp_path_factory):
    """A group directory with two runs (one with adaptive N, whose window_n is NaN-laden)."""
    root = tmp_path_factory.mktemp("export")
    for name, c in (("plain", Config(**SMALL)),
                    ("adaptive", Config.create(adaptive_n={"n_min": 2, "n_max": 4}, **SMALL))):
        experiment.save(experiment.run(c, n_seeds=2, n_tasks=7, chunk_size=7),
                        str(root / name))
    return str(root)


def test_frame_has_a_row_per_seed_and_task_and_every_metric(group):
    df = export.metrics_frame(group)
    assert len(df) == 2 * 2 * 7
    assert sorted(df["run"].unique()) == ["adaptive", "plain"]
    m, _ = metrics_store.load_metrics(os.path.join(group, "plain"))
    cols = set(df.columns)
    for k, v in m.items():
        want = {k} if v.ndim == 2 else {f"{k}[{j}]" for j in range(v.shape[2])}
        assert want <= cols, k
    assert "window_n" in cols  # the adaptive run's option metric
    plain = df[df.run == "plain"]
    assert plain["window_n"].isna().all()
    row = plain[(plain.seed == 1) & (plain.task == 5)].iloc[0]
    assert row["cost"] == m["cost"][1, 5] and row["steps"] == m["steps"][1, 5]
    assert row["cost_returns[1]"] == m["cost_returns"][1, 5, 1]
    np.testing.assert_allclose(plain["task_return"].to_numpy().reshape(2, 7),
                               experiment.task_returns(m))


def test_csv_round_trips_every_metric_exactly(group, tmp_path, capsys):
    out = str(tmp_path / "all.csv")
    assert cli.main(["export", group, "--csv", out]) == 0
    assert "28 rows written" in capsys.readouterr().out
    back = export.frame_to_metrics(pd.read_csv(out))
    for name in ("plain", "adaptive"):
        m, _ = metrics_store.load_metrics(os.path.join(group, name))
        assert sorted(back[name]) == sorted(m)
        for k, v in m.items():
            got = back[name][k]
            assert got.shape == v.shape, k
            np.testing.assert_array_equal(got.astype(v.dtype), v, err_msg=f"{name}/{k}")


def test_export_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["export", str(tmp_path / "nothing")]) == 2
    assert "no pblrl run directories found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["export", str(tmp_path), "--csv", "a.csv", "--parquet", "b.pq"])
