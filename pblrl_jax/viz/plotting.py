"""Learning curves and bounds of run directories (matplotlib, Agg backend: no display needed).

`plot_dirs(dirs, "fig.png")` writes
  - fig.png: task return (`metrics.task_returns`: the mean over all of a task's episodes)
    against task index, one curve per run, each seed EMA-smoothed (debiased, weight 0.99 as
    in the paper), the mean over seeds with a band: by default the 95% bootstrap interval of
    the mean over seeds at each task (`intervals.mean_band`), or +-std, the paper's +-0.1 std;
  - fig_bounds.png: bound_sqrt, bound_klinv, window_cost and KL(P||P0) at each meta update
    (metrics where is_meta), mean over seeds and the same band, against the task index of the
    update;
  - fig_meta.png, for runs with the PB-LRL options (docs/EXTENSIONS.md): the window length N
    each seed chose (`adaptive_n`) and the effective sample size of the importance weights and
    the meta steps taken per update (`meta_steps > 1`).
Runs may be partial (a run in progress plots what its metrics files hold).
"""

from __future__ import annotations

import os
import re
import textwrap
import warnings
from typing import Optional

import numpy as np

BANDS = ("ci95", "std", "0.1std", "none")
# The square-root form is not clipped to [0, 1] (above 1 it says nothing); the others are.
BOUND_UNITS = {"bound_sqrt": "bound on the cost (above 1: vacuous)",
               "bound_klinv": "cost in [0, 1]", "window_cost": "cost in [0, 1]", "kl": "nats"}
BOUND_KEYS = (("bound_sqrt", "bound, square-root form (eq. 5)"),
              ("bound_klinv", "bound, kl-inverse form"),
              ("window_cost", "window mean cost"),
              ("kl", "KL(P || P0)"))


def ema(x: np.ndarray, weight: float) -> np.ndarray:
    """Debiased exponential moving average along the last axis (weight 0 = no smoothing)."""
    x = np.asarray(x, np.float64)
    if weight <= 0:
        return x.copy()
    out = np.empty_like(x)
    acc = np.zeros(x.shape[:-1])
    norm = 0.0
    for t in range(x.shape[-1]):
        acc = weight * acc + (1 - weight) * x[..., t]
        norm = weight * norm + (1 - weight)
        out[..., t] = acc / norm
    return out


def _labels(dirs: list[str], names: Optional[list[str]] = None) -> list[tuple[str, str]]:
    """[(label, run_dir)] for the runs found under each of `dirs`; a directory is named by
    `names[i]` where given, else by its base name."""
    from pblrl_jax.runs.rundir import find_runs

    if names is not None and len(names) != len(dirs):
        raise ValueError(f"names={names!r}: give one name per directory ({len(dirs)})")
    out = []
    for i, d in enumerate(dirs):
        runs = find_runs(d)
        if not runs:
            raise FileNotFoundError(f"{d}: no pblrl run directories found")
        base = os.path.basename(os.path.normpath(d)) if names is None else names[i]
        for r in sorted(runs, key=lambda r: value_order(os.path.relpath(r, d))):
            rel = os.path.relpath(r, d)
            if rel == ".":
                label = base
            else:
                label = rel if len(dirs) == 1 else f"{base}/{rel}"
            out.append((label, r))
    return out


_NUMBER = re.compile(r"((?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)")


def value_order(name: str) -> tuple:
    """A sort key of run names that orders the numbers in them by value: N=25, N=50, N=100
    (text order would put N=100 first); the text between numbers in text order."""
    parts = _NUMBER.split(name)
    return tuple(float(p) if i % 2 else p for i, p in enumerate(parts))


def _name(label: str, cfg: dict) -> str:
    from pblrl_jax.core.methods import uses_window

    if cfg.get("adaptive_n"):
        a = cfg["adaptive_n"]
        return f"{label} (adaptive N in [{a.get('n_min')}, {a.get('n_max')}])"
    if "N=" in label or not uses_window(cfg.get("method", "pblrl")):
        return label
    return f"{label} (N={cfg.get('N')})"


def _title(configs: list[dict]) -> str:
    envs = sorted({c.get("env", "?") for c in configs})
    if len(envs) == 1:
        kws = {str(c.get("env_kwargs")) for c in configs}
        kw = configs[0].get("env_kwargs", {}) if len(kws) == 1 else {}
        kw_s = ", ".join(f"{k}={v}" for k, v in kw.items())
        return envs[0] + (f" ({kw_s})" if kw_s else "")
    return " vs ".join(envs)


def has_bound(m: dict) -> bool:
    """Whether a run's metrics hold a bound to draw (MAML's meta updates record NaN there)."""
    return bool("is_meta" in m and np.any(m["is_meta"][0]) and any(
        key in m and not np.all(np.isnan(m[key])) for key, _ in BOUND_KEYS))


def default_ema(n_tasks: int) -> float:
    """The paper's 0.99, or less for short runs: the EMA's effective window 1 / (1 - w) is kept
    to at most a tenth of the run (0.95 at 200 tasks), so its curve does not lag the returns."""
    return float(min(0.99, max(0.0, 1.0 - 10.0 / max(n_tasks, 1))))


def plot_dirs(dirs: list[str], out: Optional[str] = None, ema_weight: Optional[float] = None,
              band: str = "ci95", title: Optional[str] = None, dpi: int = 120,
              names: Optional[list[str]] = None) -> list[str]:
    """Plots the runs at or below each of `dirs`; returns the paths written.

    `names`: a label per directory (default its base name; a run below it is NAME/REL).
    `out` defaults to DIR/plots/returns.png for one DIR; `ema_weight` to `default_ema` of the
    longest run."""
    import matplotlib

    matplotlib.use("Agg")

    from pblrl_jax.runs import rundir

    if band not in BANDS:
        raise ValueError(f"band={band!r}: allowed {BANDS}")
    if ema_weight is not None and not 0 <= ema_weight < 1:
        raise ValueError(f"ema={ema_weight!r}: allowed 0 <= ema < 1")
    if out is None:
        if len(dirs) != 1:
            raise ValueError("several directories: give --out FILE.png")
        out = rundir.RunPaths(dirs[0]).returns_plot
    runs, run_dirs = _load_runs(dirs, names)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    if ema_weight is None:
        ema_weight = default_ema(max(m["steps"].shape[1] for _, m, _ in runs))
    head = title or _title([c for _, _, c in runs])
    root, ext = os.path.splitext(out)
    ext = ext or ".png"
    written = [_plot_returns(runs, out, ema_weight, band, head, dpi)]
    # `pblrl certify`'s output, oldest first.
    meta_runs = [(_name(lb, c), m, rundir.read_certificates(r))
                 for (lb, m, c), r in zip(runs, run_dirs) if has_bound(m)]
    if meta_runs:
        written.append(_plot_bounds(meta_runs, f"{root}_bounds{ext}", band, head, dpi))
    span_runs = [(lb, certs[-1]) for lb, _, certs in meta_runs
                 if certs and certs[-1]["seeds"] and "span_candidates" in certs[-1]["seeds"][0]]
    if span_runs:
        written.append(plot_spans(span_runs, f"{root}_spans{ext}", head, dpi))
    option_runs = [(_name(lb, c), m) for lb, m, c in runs
                   if "window_n" in m or "meta_ess" in m]
    if option_runs:
        written.append(_plot_meta_options(option_runs, f"{root}_meta{ext}", head, dpi))
    return written


def _load_runs(dirs: list[str], names: Optional[list[str]] = None) -> tuple[list, list]:
    """([(label, metrics, config mapping)], [run dir]) of the runs at or below `dirs` that
    have at least one finished chunk; a run whose config.yaml was edited is warned about."""
    import sys

    from pblrl_jax.runs import metrics_store, rundir

    runs, run_dirs = [], []
    for label, r in _labels(dirs, names):
        m, covered = metrics_store.load_metrics(r, check_config=False)  # warned, below
        if covered == 0:
            continue
        warning = rundir.config_edited(r)
        if warning:
            print(f"pblrl plot: warning: {warning}", file=sys.stderr)
        runs.append((label, m, rundir.read_config_mapping(r)))
        run_dirs.append(r)
    if not runs:
        raise FileNotFoundError(f"{', '.join(dirs)}: no metrics yet (no finished chunk)")
    return runs, run_dirs


def _band_text(band: str) -> str:
    return {"ci95": "95% bootstrap CI of the mean", "std": "±1 std", "0.1std": "±0.1 std",
            "none": "no band"}[band]


def _plot_returns(runs: list, out: str, ema_weight: float, band: str, head: str,
                  dpi: int) -> str:
    """The learning curves: each run's EMA-smoothed task return, mean and band over seeds."""
    import matplotlib.pyplot as plt

    from pblrl_jax.core.metrics import task_returns

    seeds = sorted({m["steps"].shape[0] for _, m, _ in runs})
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for label, m, cfg in runs:
        ret = ema(task_returns(m), ema_weight)  # [S, T]
        mean = ret.mean(axis=0)
        x = np.arange(1, ret.shape[1] + 1)
        (line,) = ax.plot(x, mean, label=_name(label, cfg), lw=1.5)
        _band(ax, x, ret, mean, band, line.get_color())
    ax.set_xlabel("task index")
    ax.set_ylabel("task return (mean over its episodes)")
    # Long task descriptions (LunarLander-Goal's kwargs) would run off the figure: wrap them.
    ax.set_title(textwrap.fill(f"{head}: task return, EMA {ema_weight:g}, {_band_text(band)} "
                               f"over {'/'.join(map(str, seeds))} seeds", 95), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _plot_bounds(meta_runs: list, out: str, band: str, head: str, dpi: int) -> str:
    """The PAC-Bayes bound's panels at each meta update, with the certificates' markers."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 6.4), sharex=True)
    for ax, (key, desc) in zip(axes.flat, BOUND_KEYS):
        for label, m, certs in meta_runs:
            if key not in m or np.all(np.isnan(m[key])):
                continue
            # Tasks where any seed updated (adaptive N: the seeds' windows end apart).
            idx = np.nonzero(np.any(m["is_meta"], axis=0))[0]
            v = np.asarray(m[key][:, idx], np.float64)  # [S, M], NaN where a seed did not
            mean = np.nanmean(v, axis=0)
            (line,) = ax.plot(idx + 1, mean, label=label, lw=1.2, marker="." if
                              len(idx) < 40 else None)
            _band(ax, idx + 1, v, mean, band, line.get_color())
            if certs and key in ("bound_sqrt", "bound_klinv", "window_cost"):
                _certificate_markers(ax, key, label, certs, idx, line.get_color())
        ax.set_title(desc, fontsize=9)
        ax.set_ylabel(BOUND_UNITS[key], fontsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # every panel's markers are named
            ax.legend(fontsize=6)
    for ax in axes[1]:
        ax.set_xlabel("task index of the meta update")
    fig.suptitle(textwrap.fill(f"{head}: PAC-Bayes bound at each meta update (mean over "
                               f"seeds, {_band_text(band)})", 110), fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def _certificate_markers(ax, key: str, label: str, certs: list, idx, color) -> None:
    """`pblrl certify`'s figures on a bound panel: the held-out zero-shot cost of each certified
    window's P, at the meta update that closed the window (older certificates: the last); on
    the kl-inverse panel also the learned P_{k+1}'s certified bound and held-out cost."""
    xs = [c.get("last_meta_task", idx[-1] + 1) for c in certs]
    h = [np.array([x["heldout_cost"] for x in c["seeds"]]) for c in certs]
    ax.errorbar(xs, [v.mean() for v in h], yerr=[v.std() for v in h] if len(h[0]) > 1 else None,
                fmt="x", ms=8, capsize=3, color=color,
                label=f"{label}: held-out cost of $P_k$ ({certs[-1]['heldout_tasks']} tasks)")
    post = [c for c in certs if c["seeds"] and "posterior_bound" in c["seeds"][0]]
    if post and key == "bound_klinv":
        xp = [c["last_meta_task"] for c in post]
        for field, fmt, what in (("posterior_bound", "^", "posterior bound of $P_{k+1}$"),
                                 ("posterior_heldout_cost", "v", "held-out cost of $P_{k+1}$")):
            ax.plot(xp, [np.mean([x[field] for x in c["seeds"]]) for c in post], fmt, ms=7,
                    color=color, mfc="none", label=f"{label}: {what}")


def plot_spans(span_runs: list, out: str, head: str, dpi: int = 120) -> str:
    """The span certificates of each run's latest certificate: per seed (thin lines) and
    averaged (thick), the bound of every declared span length against the length, with the
    one-window posterior bound and the held-out cost of the same distribution for reference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for label, cert in span_runs:
        seeds = cert["seeds"]
        ns = [r["tasks"] for r in seeds[0]["span_candidates"]]
        b = np.array([[np.nan if r["bound"] is None else r["bound"]
                       for r in s["span_candidates"]] for s in seeds], np.float64)
        (line,) = ax.plot(ns, np.nanmean(b, axis=0), marker="o", lw=2,
                          label=f"{label}: span bound (mean of {len(seeds)} seeds)")
        for row in b:
            ax.plot(ns, row, lw=0.6, alpha=0.35, color=line.get_color())
        held = np.array([s["posterior_heldout_cost"] for s in seeds])
        ax.axhspan(held.min(), held.max(), color=line.get_color(), alpha=0.15,
                   label=f"{label}: held-out cost of $P_{{k+1}}$ (min to max over seeds)")
        ax.plot([seeds[0]["window_tasks"]], [np.mean([s["posterior_bound"] for s in seeds])],
                "^", ms=9, mfc="none", color=line.get_color(),
                label=f"{label}: one-window posterior bound")
    ax.set_xscale("log")
    ax.set_xlabel("span length n (tasks), the prior fixed before the span's first task")
    ax.set_ylabel("bound on the expected cost, in [0, 1]")
    conf = span_runs[0][1]["seeds"][0]["span_confidence"]
    ax.set_title(textwrap.fill(f"{head}: span certificates of the learned distribution "
                               f"(probability {conf:g} for all lengths at once)", 90),
                 fontsize=10)
    ax.grid(alpha=0.3, which="both")
    # Below the axes: with several runs the entries would cover the curves.
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=1)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def _band(ax, x, v, mean, band: str, color) -> None:
    """The band of f[S, len(x)] around its `mean` (NaN entries left out): `BANDS`."""
    if band == "none" or v.shape[0] < 2:
        return
    if band == "ci95":
        from pblrl_jax.core.intervals import mean_band

        lo, hi = mean_band(v)
    else:
        scale = {"std": 1.0, "0.1std": 0.1}[band]
        std = np.nanstd(v, axis=0)
        lo, hi = mean - scale * std, mean + scale * std
    ax.fill_between(x, lo, hi, alpha=0.2, color=color, lw=0)


def _forward_fill(v: np.ndarray) -> np.ndarray:
    """[S, T] with NaN between meta updates -> each task holds the last value seen so far
    (NaN before the first)."""
    v = np.asarray(v, np.float64)
    idx = np.where(np.isnan(v), 0, np.arange(v.shape[1]))
    return v[np.arange(v.shape[0])[:, None], np.maximum.accumulate(idx, axis=1)]


def _plot_meta_options(option_runs: list, out: str, head: str, dpi: int) -> str:
    import matplotlib.pyplot as plt

    panels = [any("window_n" in m for _, m in option_runs),
              any("meta_ess" in m for _, m in option_runs)]
    fig, axs = plt.subplots(1, sum(panels), figsize=(5.5 * sum(panels), 3.8), squeeze=False)
    it = iter(axs[0])
    axes = [next(it) if p else None for p in panels]
    for label, m in option_runs:
        if "window_n" in m:
            n = _forward_fill(m["window_n"])  # [S, T]: the N of the last closed window
            x = np.arange(1, n.shape[1] + 1)
            with warnings.catch_warnings():  # before the first meta update: all NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean_n = np.nanmean(n, axis=0)
            (line,) = axes[0].plot(x, mean_n, lw=1.4, label=f"{label}: mean")
            for row in n:
                axes[0].plot(x, row, lw=0.4, alpha=0.35, color=line.get_color())
        if "meta_ess" in m:
            idx = np.nonzero(np.any(m["is_meta"], axis=0))[0]
            for key, style in (("meta_ess_first", ":"), ("meta_ess", "-")):
                axes[1].plot(idx + 1, np.nanmean(m[key][:, idx], axis=0), style, lw=1.2,
                             label=f"{label}: {key}")
            steps = np.nanmean(m["meta_steps_taken"][:, idx], axis=0)
            axes[1].plot(idx + 1, steps / np.nanmax(m["meta_steps_taken"]), "--", lw=0.8,
                         label=f"{label}: meta steps taken / max")
    if axes[0] is not None:
        axes[0].set_title("window length N at each meta update (thin: seeds)", fontsize=9)
        axes[0].set_ylabel("tasks")
    if axes[1] is not None:
        axes[1].set_title("importance weights: ESS / n (mean over seeds)", fontsize=9)
    for ax in axs[0]:
        ax.set_xlabel("task index")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=6)
    fig.suptitle(textwrap.fill(f"{head}: PB-LRL options", 110), fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def after_run(quiet: bool):
    """The end-of-run hook `runs.session` and `runs.groups` call as `plot(label, dir)`: writes
    DIR/plots/returns.png (and _bounds) of a run or a group and says where; a failure is one
    line and never fails the finished run, unless the disk is full (then nothing else would be
    written either, and the error is raised)."""
    from pblrl_jax.runs import rundir
    from pblrl_jax.runs.distributed import say
    from pblrl_jax.runs.errors import is_disk_full

    def plot(label: str, run_or_group: str) -> None:
        try:
            written = plot_dirs([run_or_group])
        except Exception as e:
            if is_disk_full(e):
                if isinstance(e, OSError) and not e.filename:
                    e.filename = os.path.join(run_or_group, rundir.PLOTS_DIR)
                raise
            say(quiet, f"{label}: plotting failed: {e}")
            return
        say(quiet, f"{label}: plots: {', '.join(written)}")

    return plot
