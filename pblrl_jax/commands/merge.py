"""`pblrl merge OUT DIR...`: join run directories that hold disjoint seed ranges of one config
(the jobs of an array, each made with `pblrl run --seed-ids A:B`) into one run directory; group
directories of one experiment (a method list, a sweep) are merged run by run into a group.

The parts must agree on everything that determines results but the seed range (`identity()`
less seeds, seed_ids and seed_groups), on the seeds per seed group (the vmapped width, which
moves float rounding), and on the tasks done; their ranges must not overlap and must leave no
gap. The merged run holds seeds A..B-1 with seed_groups = the parts' groups added up, so it is
the run `pblrl run --seed-ids A:B --seed-groups G` would have made: its metrics are the parts'
rows side by side, bit for bit, and so are its checkpoints (one per step that every part still
keeps), which is what lets `pblrl resume OUT` continue it (after raising `tasks`, say).
`info`, `plot`, `export`, `compare` and `certify` read it as one run.

Everything is written through `rundir` (config.yaml, metrics chunks, progress.json,
summary.json) and `checkpoint.Checkpointer`; nothing in the parts is changed.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Optional

import numpy as np

from pblrl_jax.runs import metrics_store, rundir, runformat
from pblrl_jax.runs.errors import RunDirError
from pblrl_jax.runs.runformat import RunSpec

# Identity keys a merge may see differ between parts: they describe the seed range.
RANGE_KEYS = ("seeds", "seed_ids", "seed_groups")
MERGEABLE_STATUS = ("finished", "interrupted")


@dataclasses.dataclass(frozen=True)
class Part:
    """One run directory to merge: its spec, progress and the tasks its metrics cover."""

    path: str
    spec: RunSpec
    progress: dict
    covered: int  # tasks of the contiguous metrics from task 0


def range_identity(spec: RunSpec) -> dict:
    """The identity of `spec` without its seed range: what every part must share."""
    return {k: v for k, v in spec.identity().items() if k not in RANGE_KEYS}


def check_ranges(ranges: list[tuple[str, int, int]]) -> tuple[int, int]:
    """(A, B), the union of the parts' seed ranges [(path, a, b)] (sorted by a), which must be
    disjoint and leave no gap; raises RunDirError naming the two parts otherwise."""
    for (p0, a0, b0), (p1, a1, b1) in zip(ranges, ranges[1:]):
        if a1 < b0:
            raise RunDirError(f"seed ranges overlap: {p0} holds seeds {a0}:{b0} and {p1} holds "
                              f"{a1}:{b1}; each seed may come from one run only")
        if a1 > b0:
            raise RunDirError(f"seed ranges leave a gap: {p0} ends at seed {b0} and {p1} starts "
                              f"at {a1}; run --seed-ids {b0}:{a1} and merge it too")
    return ranges[0][1], ranges[-1][2]


def chunk_bounds(steps: list[int], done: int) -> list[tuple[int, int]]:
    """The merged metrics files' task ranges [(a, b)]: cut at each common checkpoint step (so
    each checkpoint's files are exactly those ending at or before it), covering [0, done)."""
    cuts = sorted({s for s in steps if 0 < s < done} | {done})
    return list(zip([0] + cuts[:-1], cuts))


def concat_seeds(trees: list):
    """The parts' pytrees (leading axis S_i on every leaf) joined along the seed axis."""
    import jax

    return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs], axis=0), *trees)


def read_parts(dirs: list[str]) -> list[Part]:
    """The parts, checked one by one (a run directory, not being written, stopped or
    finished) and sorted by their first seed."""
    parts = []
    for d in dirs:
        if not rundir.is_run_dir(d):
            raise RunDirError(f"{d} is not a pblrl run directory (merge takes the run or group "
                              "directories of one experiment, e.g. the jobs of an array)")
        rundir.check_unlocked(d)
        prog = rundir.read_progress(d)
        if prog.get("status") not in MERGEABLE_STATUS:
            raise RunDirError(f"{d} is {prog.get('status')!r}, not finished or interrupted: "
                              f"`pblrl resume {d}` first")
        _, covered = metrics_store.load_metrics(d)
        parts.append(Part(d, rundir.read_spec(d), prog, covered))
    return sorted(parts, key=lambda p: p.spec.seed_start)


def check_parts(parts: list[Part]) -> None:
    """Refuses parts that do not make one run: identity (less the seed range), seeds per seed
    group, tasks done; one line naming the first difference."""
    first = parts[0]
    ident = range_identity(first.spec)
    width = first.spec.seeds // first.spec.seed_groups
    for p in parts[1:]:
        diffs = runformat.diff_identity(ident, range_identity(p.spec))
        if diffs:
            k, a, b = diffs[0]
            raise RunDirError(f"{p.path} is not the config of {first.path}: {k}: {a!r} -> {b!r}"
                              + (f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""))
        w = p.spec.seeds // p.spec.seed_groups
        if w != width:
            raise RunDirError(
                f"{p.path} runs {w} seeds per seed group and {first.path} {width}: the merged "
                "run would match no single run's rounding; rerun the jobs with --seed-groups "
                "giving equal groups (each job's seeds / gcd of the seeds and the seeds per "
                "job: scripts/slurm_array.sbatch)")
        for key, va, vb in (("tasks done", first.progress.get("tasks_done"),
                             p.progress.get("tasks_done")),
                            ("tasks with metrics", first.covered, p.covered)):
            if va != vb:
                raise RunDirError(f"{p.path} has {vb} {key} and {first.path} {va}: resume the "
                                  "shorter one to the same task first")


def merged_spec(parts: list[Part], a: int, b: int) -> RunSpec:
    """The spec of the merged run: seeds a..b-1, the parts' seed groups added up, the first
    part's settings (tasks the most planned)."""
    return dataclasses.replace(
        parts[0].spec, seeds=b - a, seed_start=a,
        seed_groups=sum(p.spec.seed_groups for p in parts),
        tasks=max(p.spec.tasks for p in parts))


@dataclasses.dataclass(frozen=True)
class Plan:
    """A checked merge of one run: its parts, the merged spec, tasks done, common steps."""

    parts: list
    spec: RunSpec
    done: int
    steps: list


def plan_run(dirs: list[str]) -> Plan:
    """The merge of the run directories `dirs`, every check made (nothing written)."""
    parts = read_parts(dirs)
    check_parts(parts)
    a, b = check_ranges([(p.path, *p.spec.seed_range) for p in parts])
    done = int(parts[0].progress["tasks_done"])
    if not done or parts[0].covered != done:
        raise RunDirError(f"{parts[0].path} has {parts[0].covered} tasks of metrics for "
                          f"{done} tasks done: nothing to merge yet")
    steps = sorted(set.intersection(*(set(rundir.checkpoint_steps(p.path)) for p in parts)))
    return Plan(parts, merged_spec(parts, a, b), done, [s for s in steps if s <= done])


def merged_experiment(mapping: dict, spec: RunSpec) -> dict:
    """A group's experiment.yaml mapping with the merged seed range and seed groups."""
    out = {k: v for k, v in mapping.items() if k not in ("seeds", "seed_ids")}
    a, b = spec.seed_range
    out.update({"seed_ids": runformat.format_seed_range(a, b)} if a else {"seeds": b})
    out["seed_groups"] = spec.seed_groups
    return out


def merge(out: str, dirs: list[str], overwrite: bool = False, quiet: bool = False,
          plot: bool = True) -> dict:
    """Writes the merged run of the run directories `dirs` into `out` or, when they are group
    directories of one experiment (a method list, a sweep), each of their runs merged into
    out/<run>; returns {out, seed_ids, tasks_done, checkpoints, parts} (with `runs`, one such
    dict per run, for groups). Raises RunDirError (one line, nothing written) when they do not
    make one run (or one experiment)."""
    from pblrl_jax.runs.distributed import say
    from pblrl_jax.viz import plotting

    if len(dirs) < 2:
        raise RunDirError("merge needs at least two run directories")
    real = {os.path.realpath(d) for d in dirs}
    if len(real) != len(dirs):
        raise RunDirError("a run directory is given twice")
    if os.path.realpath(out) in real:
        raise RunDirError(f"{out} is one of the runs to merge: give a new OUT")
    groups = [rundir.is_group_dir(d) for d in dirs]
    if any(groups) and not all(groups):
        raise RunDirError(f"{dirs[groups.index(True)]} is a group directory and "
                          f"{dirs[groups.index(False)]} is not: merge runs with runs, groups "
                          "with groups")
    if not all(groups):
        plan = plan_run(dirs)
        rundir.prepare_out(out, overwrite)
        result = write_run(out, plan)
    else:
        exps = [rundir.read_experiment(d) for d in dirs]
        names = [s.name for s in exps[0].runs]
        for d, e in zip(dirs[1:], exps[1:]):
            if [s.name for s in e.runs] != names:
                raise RunDirError(f"{d} holds the runs {[s.name for s in e.runs]} and "
                                  f"{dirs[0]} {names}: not one experiment")
        plans = {n: plan_run([os.path.join(d, n) for d in dirs]) for n in names}
        rundir.prepare_out(out, overwrite)
        with rundir.RunLock(out):
            rundir.write_experiment(out, merged_experiment(exps[0].doc, plans[names[0]].spec),
                                    header="Merged by `pblrl merge` from " + ", ".join(
                                        os.path.abspath(d) for d in dirs)
                                    + ".\n`pblrl resume` continues its runs.")
            runs = [write_run(os.path.join(out, n), plans[n]) for n in names]
        result = dict(runs[0], out=out, runs=runs)
    if plot:
        plotting.after_run(quiet)(out, out)
    steps = result["checkpoints"]
    say(quiet, f"{out}: merged {len(dirs)} " + ("groups" if all(groups) else "runs")
        + f": seeds {result['seed_ids']}, {result['tasks_done']} tasks, checkpoints "
        + (f"{steps}" if steps else "none (the parts keep no common step)")
        + (f", {len(result['runs'])} runs each" if all(groups) else "")
        + "; " + width_note(result["width"], result["seeds"], result["groups"]))
    return result


def width_note(width: int, seeds: int, groups: int) -> str:
    """What the merged run equals: the run of its seeds in groups of the parts' width, bit for
    bit; a run of another width (one call included) only up to float rounding."""
    return (f"{width} seed{'s' * (width > 1)} per seed group: equal bit for bit to the run of "
            f"these {seeds} seeds with --seed-groups {groups}, to a run of another width "
            "(--seed-groups 1 included) up to float rounding")


def write_run(out: str, plan: Plan) -> dict:
    """Writes the merged run `plan` into `out` (new or emptied by `rundir.prepare_out`)."""
    from pblrl_jax.runs.start import make_trainer

    parts, spec, done, steps = plan.parts, plan.spec, plan.done, plan.steps
    os.makedirs(out, exist_ok=True)
    with rundir.RunLock(out):
        sources = [{"dir": os.path.abspath(p.path), "seed_ids": runformat.format_seed_range(
            *p.spec.seed_range)} for p in parts]
        rundir.write_config(out, spec, header=(
            f"Merged by `pblrl merge` on {time.strftime('%Y-%m-%d %H:%M:%S')} from\n"
            + "\n".join(f"  {s['dir']} (seeds {s['seed_ids']})" for s in sources)
            + "\nIt is the run of these seeds with this config: `pblrl resume` continues it."))
        written = _write_metrics(out, parts, chunk_bounds(steps, done))
        totals = {k: sum(float(p.progress.get(k, 0.0)) for p in parts)
                  for k in ("run_s", "compile_s")}
        totals["env_steps"] = sum(int(p.progress.get("env_steps", 0)) for p in parts)
        if steps:
            _write_checkpoints(out, parts, spec, make_trainer(spec), steps, written)
        finished = all(p.progress.get("status") == "finished" for p in parts) and (
            done >= spec.tasks)
        progress = {"status": "finished" if finished else "interrupted", "tasks_done": done,
                    "tasks": spec.tasks, "seeds": spec.seeds,
                    "identity_hash": spec.identity_hash(),
                    "sessions": max(int(p.progress.get("sessions", 1)) for p in parts),
                    "merged_from": sources, "updated_at": time.time(), **totals}
        if not finished:
            progress["message"] = "merged from runs stopped before their last task"
        if "last_meta" in parts[0].progress:
            progress["last_meta"] = _mean_last_meta(parts)
        rundir.write_progress(out, progress)
        metrics_store.write_summary(out, spec.config, totals["run_s"] + totals["compile_s"],
                             totals["compile_s"], {"tasks_planned": spec.tasks,
                                                   "identity_hash": spec.identity_hash(),
                                                   "merged_from": sources})
    return {"out": out, "seed_ids": runformat.format_seed_range(*spec.seed_range),
            "tasks_done": done, "checkpoints": steps, "parts": sources, "seeds": spec.seeds,
            "groups": spec.seed_groups, "width": spec.seeds // spec.seed_groups}


def _write_metrics(out: str, parts: list[Part], bounds: list[tuple[int, int]]) -> list:
    """The parts' metrics side by side (seed axis 0), written as one file per range of
    `bounds`; returns [(end task, file name, SHA-256)]."""
    loaded = [metrics_store.load_metrics(p.path)[0] for p in parts]
    keys = sorted(loaded[0])
    for p, m in zip(parts[1:], loaded[1:]):
        if sorted(m) != keys:
            raise RunDirError(f"{p.path} records the metrics {sorted(m)}, {parts[0].path} {keys}")
    written = []
    for a, b in bounds:
        chunk = {k: np.concatenate([m[k][:, a:b] for m in loaded], axis=0) for k in keys}
        written.append((b, *metrics_store.write_chunk(out, a, b, chunk)))
    return written


def _write_checkpoints(out: str, parts: list[Part], spec: RunSpec, trainer, steps: list[int],
                       written: list) -> None:
    """One checkpoint per common step: the parts' states (each restored and checked against
    its own config) joined along the seed axis, with the merged run's identity and the merged
    metrics files up to that step."""
    from pblrl_jax.runs.checkpoint import Checkpointer
    from pblrl_jax.runs.start import restore

    ckpt = Checkpointer(rundir.RunPaths(out).checkpoints, keep=max(spec.keep, len(steps)))
    try:
        for step in steps:
            states, metas = [], []
            for p in parts:
                st, meta, c = restore(p.path, p.spec, trainer, step)
                c.close(quiet=True)
                states.append(st)
                metas.append(meta)
            state = concat_seeds(states)
            totals = {k: sum(float(m.get("totals", {}).get(k, 0.0)) for m in metas)
                      for k in ("run_s", "compile_s")}
            totals["env_steps"] = sum(int(m.get("totals", {}).get("env_steps", 0))
                                      for m in metas)
            files = {name: digest for end, name, digest in written if end <= step}
            ckpt.save(step, state, {
                "identity": spec.identity(), "identity_hash": spec.identity_hash(),
                "config": spec.to_dict(), "metrics_files": files, "totals": totals,
                "saved_at": time.time(), "merged": True})
        ckpt.close()
    except BaseException:
        ckpt.close(quiet=True)
        raise


def _mean_last_meta(parts: list[Part]) -> Optional[dict]:
    """progress.json's last_meta of the merged run: the parts' means weighted by their seeds."""
    metas = [(p.progress.get("last_meta") or {}, p.spec.seeds) for p in parts]
    out = dict(metas[0][0])
    for k, v in metas[0][0].items():
        if k != "task" and all(isinstance(m.get(k), (int, float)) for m, _ in metas):
            out[k] = sum(m[k] * s for m, s in metas) / sum(s for _, s in metas)
    return out


MERGE_EPILOG = """\
examples:
  pblrl run experiments/fig2a.yaml --seed-ids 0:5 --seed-groups 1 --out runs/job0   # job 0
  pblrl run experiments/fig2a.yaml --seed-ids 5:10 --seed-groups 1 --out runs/job1  # job 1
  pblrl merge runs/fig2a runs/job0 runs/job1   # = seeds 0:10 with --seed-groups 2, bit for bit

Refused (one line, nothing written) unless the runs share their config but the seed range,
their seeds per seed group and their tasks done, and their ranges neither overlap nor leave
a gap. Checkpoints are merged at every step all runs keep. The merged run equals the run of
its seeds with groups of the parts' width bit for bit (its message says which), a run of
another width up to float rounding. Parts of unequal sizes (7 seeds as 3 + 3 + 1) share a
width with --seed-groups (B - A) / gcd(seeds, seeds per job) per job, as
scripts/slurm_array.sbatch does.
"""


def register(sub, fmt) -> None:
    """`pblrl merge`'s flags."""
    mg = sub.add_parser("merge", help="join runs of one config holding disjoint seed ranges",
                        description="Join run directories of one config that hold disjoint "
                                    "seed ranges (`pblrl run --seed-ids A:B`, e.g. the jobs of "
                                    "an array) into one run directory: metrics, checkpoints, "
                                    "progress and summary, read by info, plot, export, certify "
                                    "and continued by resume as one run.",
                        epilog=MERGE_EPILOG, formatter_class=fmt)
    mg.add_argument("out", metavar="OUT", help="the merged run directory (new)")
    mg.add_argument("dirs", metavar="DIR", nargs="+", help="run directories to merge")
    mg.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    mg.add_argument("--quiet", action="store_true", help="no messages")
    mg.add_argument("--no-plot", action="store_true", help="do not write OUT/plots/")
    mg.set_defaults(main=main)


def main(a) -> int:
    merge(a.out, a.dirs, overwrite=a.overwrite, quiet=a.quiet, plot=not a.no_plot)
    return 0
