"""Run metrics as one tidy table: a row per (run, seed, task), a column per metric.

    from pblrl_jax.viz.export import metrics_frame
    df = metrics_frame("runs/fig6a")          # a run, or a group / sweep directory
    df.groupby("run").task_return.mean()

Columns: `run` (the run's path relative to the directory given; "." for a single run), `seed`
(the seed id), `task` (0-based), then every metric of `metrics.METRIC_DOCS` /
`OPTION_METRIC_DOCS` the run recorded, in its own dtype: an [S, T] metric is one column, an
[S, T, E] one (the episodes' returns) is E columns `name[0]` .. `name[E-1]`; and `task_return`
(`metrics.task_returns`). Runs of one group that record different metrics (an option on in one of them) share the
columns; a run's missing ones are empty (NaN). `frame_to_metrics` inverts it (dropping, per run,
option metrics that are all empty), so a CSV written by `write` and read
back with pandas gives every metric array exactly (floats are written with enough digits).

pandas and pyarrow (parquet) are the `export` extra (`pip install -e ".[export]"`).
"""

from __future__ import annotations

import os
import re

import numpy as np

from pblrl_jax.runs import console, metrics_store, rundir
from pblrl_jax.runs.errors import RunDirError
from pblrl_jax.core.metrics import OPTION_METRIC_DOCS, task_returns

FORMATS = ("csv", "parquet")
_EPISODE_COLUMN = re.compile(r"^(.*)\[(\d+)\]$")


def _pandas():
    try:
        import pandas
    except ImportError:
        raise RunDirError('export needs pandas: pip install -e ".[export]" (the export extra; '
                          "or pip install pandas)") from None
    return pandas


def metrics_frame(path: str):
    """A pandas DataFrame of every run at or below `path` (see the module doc)."""
    pd = _pandas()
    runs = rundir.find_runs(path)
    if not runs:
        raise RunDirError(f"{path}: no pblrl run directories found")
    frames = []
    for run in runs:
        m, done = metrics_store.load_metrics(run)
        if not done:
            continue
        n_seeds = next(iter(m.values())).shape[0]
        cols = {"run": np.full(n_seeds * done, os.path.relpath(run, path), dtype=object),
                "seed": np.repeat(rundir.seed_ids(run, n_seeds), done),
                "task": np.tile(np.arange(done), n_seeds)}
        for k in sorted(m):
            v = m[k]
            if v.ndim == 2:
                cols[k] = v.reshape(-1)
            else:
                for j in range(v.shape[2]):
                    cols[f"{k}[{j}]"] = v[:, :, j].reshape(-1)
        cols["task_return"] = task_returns(m).reshape(-1)
        frames.append(pd.DataFrame(cols))
    if not frames:
        raise RunDirError(f"{path}: no metrics recorded yet")
    return pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]


def frame_to_metrics(df) -> dict:
    """{run: {metric: array [S, T, ...]}} from a `metrics_frame` (or its CSV read back)."""
    out = {}
    skip = {"run", "seed", "task", "task_return"}
    for run, part in df.groupby("run", sort=False):
        part = part.sort_values(["seed", "task"])
        n_seeds, n_tasks = part["seed"].nunique(), part["task"].nunique()
        m, episodes = {}, {}
        for col in part.columns:
            if col in skip:
                continue
            hit = _EPISODE_COLUMN.match(col)
            v = part[col].to_numpy().reshape(n_seeds, n_tasks)
            if col in OPTION_METRIC_DOCS and np.isnan(v.astype(np.float64)).all():
                continue  # a group's table: another run's option, absent from this one
            if hit:
                episodes.setdefault(hit.group(1), {})[int(hit.group(2))] = v
            else:
                m[col] = v
        for k, parts in episodes.items():
            m[k] = np.stack([parts[j] for j in sorted(parts)], axis=-1)
        out[run] = m
    return out


def write(path: str, out: str, fmt: str = "csv") -> int:
    """Writes `metrics_frame(path)` to `out` ("-": stdout, CSV only); returns the rows."""
    if fmt not in FORMATS:
        raise RunDirError(f"export format {fmt!r} is invalid: allowed one of {list(FORMATS)}")
    if fmt == "parquet":
        if out == "-":
            raise RunDirError("--parquet needs a file name, not '-'")
        if not any(_importable(m) for m in ("pyarrow", "fastparquet")):
            raise RunDirError('--parquet needs pyarrow: pip install pyarrow (it is in the export '
                              'extra: pip install -e ".[export]"), or use --csv')
    df = metrics_frame(path)
    if out == "-":
        # pandas prints float32 values in their shortest exact form and float64 ones exactly.
        console.result(df.to_csv(index=False), end="")
    elif fmt == "parquet":
        _atomic(out, lambda tmp: df.to_parquet(tmp, index=False))
    else:
        _atomic(out, lambda tmp: df.to_csv(tmp, index=False))
    return len(df)


def _importable(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def _atomic(out: str, write) -> None:
    """`write(tmp)`, then tmp renamed to `out`: a failed write leaves neither a partial `out`
    nor the temporary, and its error names `out`."""
    tmp = os.path.join(os.path.dirname(out) or ".", f".{os.path.basename(out)}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, out)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, OSError):
            raise RunDirError(f"{out}: cannot write the export: {e.strerror or e}") from None
        raise
