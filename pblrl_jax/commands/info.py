"""`pblrl info`: a run's config, progress, checkpoints and latest metrics."""

from __future__ import annotations

import json
import os
import socket

from pblrl_jax.runs import metrics_store, rundir
from pblrl_jax.runs.errors import ConfigError, DamagedMetrics, RunDirError


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
        return True
    except (OSError, TypeError, ValueError):
        return False


def info_dict(run_dir: str) -> dict:
    prog = rundir.read_progress(run_dir)
    status = prog.get("status", "?")
    if status in ("running", "starting") and (prog.get("host") == socket.gethostname()
                                               and (not _pid_alive(prog.get("pid"))
                                                    or not rundir.is_locked(run_dir))):
        status = "stopped (its process is gone: killed?)"
    try:
        cfg = rundir.read_config_mapping(run_dir)
    except ConfigError as e:
        cfg = {"error": str(e)}
    return {"run_dir": run_dir, "status": status, "progress": prog, "config": cfg,
            "warning": rundir.config_edited(run_dir),
            "checkpoints": rundir.checkpoint_steps(run_dir),
            "metrics_chunks": len(rundir.list_chunks(run_dir)),
            "metrics_damage": _metrics_damage(run_dir)}


def _metrics_damage(run_dir: str):
    """The one-line message of the run's damaged metrics (metrics_store.checked_chunks), or None."""
    try:
        metrics_store.check_metrics(run_dir)
    except DamagedMetrics as e:
        return str(e)
    return None


def compare(dir_a: str, dir_b: str, last: int = 200) -> dict:
    """`pblrl compare`: per run, the per-seed mean return over all tasks and over the last
    `last` tasks with their intervals (`intervals.interval`), and the probability that a seed
    of A beats a seed of B (`intervals.probability_of_improvement`), read from the metrics on
    disk (finished or not: the tasks both runs have done)."""
    from pblrl_jax.core import intervals
    from pblrl_jax.core.metrics import task_returns

    rets = []
    for d in (dir_a, dir_b):
        if not rundir.is_run_dir(d):
            raise RunDirError(f"{d} is not a pblrl run directory")
        m, done = metrics_store.load_metrics(d)
        if done == 0:
            raise RunDirError(f"{d}: no metrics yet (no finished chunk)")
        rets.append(task_returns(m))
    t = min(r.shape[1] for r in rets)
    w = min(last, t)
    out = {"runs": [dir_a, dir_b], "tasks": t, "last": w,
           "config_differences": config_differences(dir_a, dir_b), "measures": {}}
    for name, sl in (("return_all", slice(0, t)), (f"return_last{w}", slice(t - w, t))):
        a, b = (r[:, sl].mean(axis=1) for r in rets)
        out["measures"][name] = {"a": intervals.interval(a), "b": intervals.interval(b),
                                 "probability_of_improvement":
                                     intervals.probability_of_improvement(a, b)}
    return out


def config_differences(dir_a: str, dir_b: str) -> list:
    """[(key, A's value, B's value)] of the keys that change results (`RunSpec.identity`: the
    config and seeds) on which the two runs differ."""
    from pblrl_jax.runs import runformat

    specs = [rundir.read_spec(d) for d in (dir_a, dir_b)]
    return [list(x) for x in runformat.diff_identity(*(s.identity() for s in specs))]


def differences_line(diffs: list) -> str:
    """`compare`'s one line on the runs' config differences ("" when there are none)."""
    if not diffs:
        return ""
    return ("the runs' configs differ: "
            + "; ".join(f"{k}: {json.dumps(a, default=str)} (A) vs {json.dumps(b, default=str)} "
                        "(B)" for k, a, b in diffs))


def format_compare(d: dict) -> str:
    from pblrl_jax.core.intervals import format_interval

    a, b = d["runs"]
    diffs = differences_line(d.get("config_differences", []))
    lines = [f"A: {a}", f"B: {b}"] + ([f"WARNING: {diffs}"] if diffs else [])
    lines.append(f"per-seed mean task return over the first {d['tasks']} tasks (both runs "
                 "have them); 95% percentile-bootstrap intervals over seeds")
    for name, m in d["measures"].items():
        poi = m["probability_of_improvement"]
        lines += [f"{name}:",
                  f"  A ({m['a']['n']} seeds): {format_interval(m['a'])}",
                  f"  B ({m['b']['n']} seeds): {format_interval(m['b'])}",
                  f"  P(A > B) = {poi['p']:.2f} [{poi['ci95'][0]:.2f}, {poi['ci95'][1]:.2f}]"]
    return "\n".join(lines)


def format_info(run_dir: str, d: dict = None) -> str:
    d = d or info_dict(run_dir)
    p, c = d["progress"], d["config"]
    done, total = p.get("tasks_done", 0), p.get("tasks", 0)
    lines = [f"run:         {run_dir}",
             f"status:      {d['status']}, {done}/{total} tasks "
             f"({100.0 * done / max(total, 1):.0f}%), {p.get('seeds')} seeds"
             + (f" (ids {c['seed_ids']})" if c.get("seed_ids") else "")
             + (f", merged from {len(p['merged_from'])} runs" if p.get("merged_from") else "")]
    run_s, comp_s = p.get("run_s", 0.0), p.get("compile_s", 0.0)
    if run_s:
        lines.append(f"time:        {run_s:.1f} s running + {comp_s:.1f} s compiling over "
                     f"{p.get('sessions', 1)} session(s); {done / run_s:.2f} tasks/s, "
                     f"{p.get('env_steps', 0) / run_s:.3g} env steps/s (all seeds)")
    if done < total and run_s and p.get("status") != "finished":
        lines.append(f"remaining:   ~{(total - done) * run_s / max(done, 1):.0f} s at that rate")
    ck = d["checkpoints"]
    lines.append(f"checkpoints: {ck if ck else 'none'}")
    lc = p.get("last_chunk")
    if lc:
        lines.append(f"last chunk:  tasks {lc['start']}-{lc['end']}: mean return "
                     f"{lc['mean_return']:.2f}" + (f", mean cost {lc['mean_cost']:.3f}"
                                                  if lc.get("mean_cost") is not None else "")
                     + f"  ({lc['tasks_per_s']:.2f} tasks/s, {lc['env_steps_per_s']:.3g} "
                       "steps/s)")
    lm = p.get("last_meta")
    if lm:
        fmt = {"window_cost": ".3f", "kl": ".4g", "bound_sqrt": ".3f", "bound_klinv": ".3f"}
        parts = [f"{k} {lm[k]:{f}}" for k, f in fmt.items() if lm.get(k) is not None]
        # MAML's meta updates carry no bound.
        lines.append(f"last meta:   task {lm['task']}: "
                     + (", ".join(parts) + " (mean over seeds)" if parts else "no bound (method "
                        "without a PAC-Bayes bound)"))
    summary = metrics_store.read_summary(run_dir)
    for key, what in (("return_all", "all tasks"), ("return_last200", "last 200")):
        if summary and f"{key}_mean_ci95" in summary:
            lo, hi = summary[f"{key}_mean_ci95"]
            qlo, qhi = summary[f"{key}_iqm_ci95"]
            lines.append(f"return:      {what}: mean {summary[key + '_mean']:.2f} "
                         f"[{lo:.2f}, {hi:.2f}], IQM {summary[key + '_iqm']:.2f} "
                         f"[{qlo:.2f}, {qhi:.2f}] (95% bootstrap over seeds)")
    if p.get("diverged_seeds"):
        seeds = ", ".join(f"{k} (task {v})" for k, v in p["diverged_seeds"].items())
        lines.append(f"diverged:    seeds {seeds}; their metrics are marked by `finite`, and "
                     "left out of summary.json's statistics")
    if p.get("message"):
        lines.append(f"message:     {p['message']}")
    if d["warning"]:
        lines.append(f"WARNING:     {d['warning']}")
    if d["metrics_damage"]:
        lines.append(f"DAMAGED:     {d['metrics_damage']}")
    lines.append("config:")
    for k, v in _own_keys(c).items():
        lines.append(f"  {k}: {json.dumps(v) if isinstance(v, (dict, list)) else v}")
    return "\n".join(lines)


def _own_keys(c: dict) -> dict:
    """config.yaml's keys without the options of another method than the run's: every stored
    config holds MAML's first-release options (`runformat.FIRST_RELEASE`), which a PB-LRL run
    does not read."""
    from pblrl_jax.core import methods

    owners = methods.option_keys()
    return {k: v for k, v in c.items() if owners.get(k) in (None, c.get("method"))}


def info(path: str, as_json: bool = False) -> str:
    return report(path, as_json)[0]


def report(path: str, as_json: bool = False) -> tuple[str, list[str], list[str]]:
    """(`pblrl info`'s text or JSON, the messages of the runs whose metrics are damaged, those
    of the runs whose config.yaml was edited): the command prints the report whole, then fails
    on the first damage (exit 2), and on an edit with --strict."""
    runs = rundir.find_runs(path)
    if not runs:
        raise RunDirError(f"{path}: no pblrl run directories found")
    dicts = [info_dict(r) for r in runs]
    damage = [d["metrics_damage"] for d in dicts if d["metrics_damage"]]
    edited = [d["warning"] for d in dicts if d["warning"]]
    if as_json:
        return rundir.to_json(dicts), damage, edited
    return "\n\n".join(format_info(r, d) for r, d in zip(runs, dicts)), damage, edited


INFO_EPILOG = """\
examples:
  pblrl info runs/default
  pblrl info runs/fig6a          # every run of a group
  pblrl info runs/default --json
"""


def register(sub, fmt) -> None:
    """`pblrl info` and `pblrl compare`."""
    i = sub.add_parser("info", help="show a run's config, progress and latest metrics",
                       description="Show config, progress, checkpoints and latest metrics of "
                                   "each run at or below DIR.",
                       epilog=INFO_EPILOG, formatter_class=fmt)
    i.add_argument("dir", metavar="DIR", help="run or group directory")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")
    i.add_argument("--strict", action="store_true",
                   help="exit 2 when a run's config.yaml was edited after the run was made "
                        "(the report says so in a WARNING line either way)")
    i.set_defaults(main=main)
    _compare_parser(sub, fmt)


def _compare_parser(sub, fmt) -> None:
    """`pblrl compare`'s flags."""
    cmp_ = sub.add_parser("compare", help="two runs side by side: intervals over seeds and "
                                          "the probability of improvement",
                          description="Per run, the per-seed mean task return over all tasks "
                                      "and over the last --last tasks (the tasks both runs have "
                                      "done), as mean and interquartile mean (IQM) with 95% "
                                      "percentile-bootstrap intervals over seeds, and the "
                                      "probability that a seed of A beats a seed of B with its "
                                      "interval (rliable's conventions, pblrl_jax/core/intervals.py).",
                          formatter_class=fmt)
    cmp_.add_argument("dir_a", metavar="DIR_A", help="run directory A")
    cmp_.add_argument("dir_b", metavar="DIR_B", help="run directory B")
    cmp_.add_argument("--last", type=int, default=200, metavar="K",
                      help="the late-learning measure's last tasks (default %(default)s)")
    cmp_.add_argument("--json", action="store_true", help="print JSON instead of text")
    cmp_.set_defaults(main=compare_main)


def main(a) -> int:
    import sys

    from pblrl_jax.runs import console

    text, damage, edited = report(a.dir, as_json=a.json)
    console.result(text)
    if damage:  # the report is printed whole; the damage is the error
        raise RunDirError(damage[0])
    if edited and a.strict:
        raise ConfigError(f"{edited[0]} (--strict)")
    if edited and a.json:  # the text report has its WARNING line; JSON says it on stderr too
        for line in edited:
            print(f"pblrl info: warning: {line}", file=sys.stderr)
    return 0


def compare_main(a) -> int:
    import sys

    from pblrl_jax.runs import console, rundir
    from pblrl_jax.runs.errors import ConfigError

    if a.last < 1:
        raise ConfigError(f"--last={a.last} is invalid: allowed an integer >= 1")
    d = compare(a.dir_a, a.dir_b, a.last)
    console.result(rundir.to_json(d) if a.json else format_compare(d))
    diffs = differences_line(d["config_differences"])
    if diffs and a.json:  # the text has its WARNING line; JSON says it on stderr too
        print(f"pblrl compare: warning: {diffs}", file=sys.stderr)
    return 0
