"""`pblrl certify`: restore a PB-LRL run's checkpoint, certify every seed (`certify.certify`) and
write the certificates into the run directory.

- `certify_dir(run_dir, n_tasks, delta, step, samples)`: one checkpoint (default latest); writes
  DIR/certificate.json (the latest call) and DIR/certificates/<tasks done>.json.
- `certify_all(run_dir, ..., union)`: every kept checkpoint past the first meta update (each at
  delta / K with `union`, K the number certified), so that `pblrl plot` draws the held-out cost
  at several meta updates.
"""

from __future__ import annotations

from pblrl_jax.commands import flags

import os
import time
from typing import Optional

from pblrl_jax.core import methods

from pblrl_jax.runs import metrics_store, rundir
from pblrl_jax.analysis import budget, statements
from pblrl_jax.analysis.certify import VACUOUS, initial_cost
from pblrl_jax.runs.start import load_checkpoint, make_trainer
from pblrl_jax.runs.errors import CheckpointError, ConfigError

TERMS = statements.TERMS


def _initial_cost(run_dir: str, n_seeds: int):
    """The initial policy's cost per seed, from the run's metrics files (None if missing)."""
    m, covered = metrics_store.load_metrics(run_dir)
    v = initial_cost(m) if covered else None
    return v if v is not None and v.shape[0] == n_seeds else None


def parse_spans(text: str):
    """`--span`: "auto", "off" (None) or "n1,n2,..." (a list of integers; checked against the
    run by `certify.span_candidates`)."""
    if text in ("auto", "off"):
        return None if text == "off" else "auto"
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"--span={text!r} is invalid: allowed auto, off or integers "
                          "n1,n2,... (span lengths in tasks)") from None


def statement_delta(base: float, union_windows: int = 1, seeds: int = 1,
                    joint: bool = False) -> float:
    """delta of each seed's (and each window's) statements: the requested delta divided by the
    K windows read together (--all --union) and, with --joint, by the S seeds, so that the
    headline statements of all of them hold together with probability >= 1 - 2 delta; every
    statement of the file together: `budget.joint_statements` (docs/GUARANTEES.md)."""
    return base / union_windows / (seeds if joint else 1)


def certify_dir(run_dir: str, n_tasks: int = 1000, delta: Optional[float] = None,
                step: Optional[int] = None, samples: int = 10, union_k: int = 1,
                spans="auto", span_samples: Optional[int] = None,
                span_episodes: Optional[int] = None, joint: bool = False,
                seed_groups="auto", trainer=None) -> dict:
    """Certify one checkpoint of `run_dir` and write its certificate files. `span_samples` and
    `span_episodes` default to `certify.SPAN_SAMPLES` / `SPAN_EPISODES`; `seed_groups` as
    `certify.certify`'s; `trainer`: the run's, from an earlier call (`certify_all`), so that
    the programs compiled for one checkpoint serve the next."""
    from pblrl_jax.analysis.certify import SPAN_EPISODES, SPAN_SAMPLES, certify

    span_samples = SPAN_SAMPLES if span_samples is None else span_samples
    span_episodes = SPAN_EPISODES if span_episodes is None else span_episodes

    if rundir.is_run_dir(run_dir):  # damaged metrics: one line, before any compute
        metrics_store.check_metrics(run_dir)
    spec, trainer, state, done = load_checkpoint(run_dir, step, trainer)
    if not methods.get(spec.config.method).has_bound:
        raise ConfigError(f"{run_dir}: certify needs a PB-LRL run; its method is "
                          f"{spec.config.method!r}")
    base = spec.config.delta if delta is None else delta
    each = statement_delta(base, union_k, spec.seeds, joint)
    t0 = time.perf_counter()
    parts = {}
    try:
        seeds = certify(trainer, state, n_tasks=n_tasks, delta=each, samples_per_task=samples,
                        seed_ids=spec.seed_ids,
                        initial_cost=_initial_cost(run_dir, spec.seeds), spans=spans,
                        span_samples=span_samples, span_episodes=span_episodes,
                        seed_groups=seed_groups, seconds=parts)
    except ValueError as e:
        raise ConfigError(f"{run_dir}: {e}") from None
    for s in seeds:
        s["tasks_done"] = done
    held = budget.joint_statements(each, spec.seeds, union_k, spans=spans is not None,
                                   adaptive=budget.adaptive_rule(spec.config) is not None)
    out = {
        "run_dir": os.path.abspath(run_dir), "tasks_done": done,
        # The meta update that closed the certified window (tasks are counted from 1).
        "last_meta_task": seeds[0]["window_start"] + seeds[0]["window_tasks"],
        "heldout_tasks": n_tasks, "posterior_samples_per_task": samples,
        "delta": each, "delta_requested": base, "union_windows": union_k,
        "joint_seeds": spec.seeds if joint else 1,
        # Every statement this file holds (all its seeds; with --union, the K windows' files
        # read together), each with its failure budget; joint_confidence: all at once.
        "joint_statements": held, "joint_confidence": budget.joint_confidence(held),
        # The seeds' (and windows') headline statements alone, all at once.
        "joint_headline_confidence": budget.headline_confidence(each, spec.seeds, union_k),
        "spans": spans, "span_samples_per_task": span_samples if spans is not None else None,
        "span_episodes_per_sample": span_episodes if spans is not None else None,
        "seconds": time.perf_counter() - t0,
        # Wall seconds of each evaluation, compile included (certify.certify's `seconds`).
        "part_seconds": parts,
        "all_heldout_below_bound_klinv": all(s["heldout_below_bound_klinv"] for s in seeds),
        "all_posterior_heldout_below": all(s["posterior_heldout_below"] for s in seeds),
        "any_vacuous": any(s["vacuous"] for s in seeds),
        "terms": TERMS, "seeds": seeds,
    }
    rundir.write_certificate(run_dir, out)
    return out


def certify_all(run_dir: str, n_tasks: int = 1000, delta: Optional[float] = None,
                samples: int = 10, union: bool = False, spans="auto",
                span_samples: Optional[int] = None, span_episodes: Optional[int] = None,
                joint: bool = False, seed_groups="auto") -> list[dict]:
    """`certify_dir` for every kept checkpoint that follows a meta update, oldest first.

    The held-out tasks are the same at every checkpoint (their keys depend on the seed only), so
    the certificates compare one P after another on one test set.
    """
    spec = rundir.read_spec(run_dir) if rundir.is_run_dir(run_dir) else None
    if spec is None:
        load_checkpoint(run_dir)  # raises the not-a-run-directory error
    steps = [s for s in rundir.checkpoint_steps(run_dir) if s >= spec.config.N]
    if not steps:
        raise CheckpointError(f"{run_dir}: no checkpoint at or after the first meta update (task "
                              f"{spec.config.N}); checkpoints: {rundir.checkpoint_steps(run_dir)}")
    k = len(steps) if union else 1
    # One trainer for every checkpoint: the programs (lru-cached per trainer) and their
    # executables (`programs.compiled`) are traced and compiled once, not once per checkpoint.
    trainer = make_trainer(spec)
    return [certify_dir(run_dir, n_tasks, delta, step=s, samples=samples, union_k=k,
                        spans=spans, span_samples=span_samples, span_episodes=span_episodes,
                        joint=joint, seed_groups=seed_groups, trainer=trainer)
            for s in steps]


def format_certificate(cert: dict) -> str:
    """The tables of one certificate file, its headline statement and what holds together."""
    seeds = cert["seeds"]
    clipped = bool(seeds[0].get("return_guarantee_clipped"))
    ret = "clipped_return_guarantee" if clipped else "return_guarantee"
    w = len(ret)
    rows = [f"{cert['run_dir']}: window ending at task {cert['last_meta_task']} (checkpoint at "
            f"{cert['tasks_done']}); delta {cert['delta']:g} per bound"
            + (f" (= {cert['delta_requested']:g} / {cert['union_windows']} windows)"
               if cert.get("union_windows", 1) > 1 else "")
            + f", L = {cert['posterior_samples_per_task']} thetas per window task, "
              f"M = {cert['heldout_tasks']} held-out tasks",
            "held-out costs are estimates (se: their standard error); mean<B says whether one "
            "lies below a bound, a sanity check, not a test"
            + ("; returns are of the clipped per-step rewards" if clipped else ""),
            "",
            "learned P_{k+1}: posterior bound B (PAC-Bayes + sample convergence, prob 1 - 2 delta), "
            f"guaranteed {'clipped ' if clipped else ''}return, held-out cost of P_{{k+1}}",
            f"seed  posterior_bound  {ret}  heldout_cost      se  heldout_return   mean<B  "
            "clipped_steps  verdict"]

    def below(ok: bool, vacuous: bool) -> str:
        # Lying below a vacuous bound is no evidence of anything: say so instead of "yes".
        return "vacuous" if vacuous else ("yes" if ok else "NO")

    if "span_bound" in seeds[0]:
        rows[2:2] = ["", "span certificate of P_{k+1}: the last n tasks against the prior in "
                         "force before them, best of the declared n (prob 1 - 2 delta for all)",
                     f"seed  span_bound  tasks  from_task  span_kl  {ret}  heldout_cost      "
                     "se   mean<B  clipped_steps  verdict   candidates n:bound"]
        at = 5
        for s in seeds:
            cands = " ".join(f"{r['tasks']}:{r['bound']:.3f}" if r["available"] else
                             f"{r['tasks']}:n/a" for r in s["span_candidates"])
            rows.insert(at, f"{s['seed']:>4}  {s['span_bound']:10.4f}  {s['span_tasks']:5d}  "
                            f"{s['span_start']:9d}  {s['span_kl']:7.3f}  "
                            f"{s['span_return_guarantee']:{w}.4g}  "
                            f"{s['posterior_heldout_cost']:12.4f}  "
                            f"{s['posterior_heldout_cost_se']:6.4f}  "
                            f"{below(s['span_heldout_below'], s['span_vacuous']):>7}  "
                            f"{s['span_clipped_step_fraction']:13.2%}  "
                            f"{'VACUOUS' if s['span_vacuous'] else 'certified':9} {cands}")
            at += 1
    for s in seeds:
        verdict = "VACUOUS" if s["vacuous"] else "certified"
        rows.append(f"{s['seed']:>4}  {s['posterior_bound']:15.4f}  "
                    f"{s['posterior_return_guarantee']:{w}.4g}  "
                    f"{s['posterior_heldout_cost']:12.4f}  {s['posterior_heldout_cost_se']:6.4f}"
                    f"  {s['posterior_heldout_return']:14.4g}  "
                    f"{below(s['posterior_heldout_below'], s['vacuous']):>7}  "
                    f"{s['clipped_step_fraction']:13.2%}  {verdict}")
    rows += ["",
             "P_k (generated window k): test-set bound, training-time PAC-Bayes bounds, held-out "
             "cost of P_k",
             "seed  window_cost  test_bound_pk  bound_sqrt  bound_klinv  bound_klinv_mc  "
             "heldout_cost      se  mean<klinv"]
    for s in seeds:
        rows.append(f"{s['seed']:>4}  {s['window_cost']:11.4f}  {s['test_bound_pk']:13.4f}  "
                    f"{s['bound_sqrt']:10.4f}  {s['bound_klinv']:11.4f}  "
                    f"{s['bound_klinv_mc']:14.4f}  {s['heldout_cost']:12.4f}  "
                    f"{s['heldout_cost_se']:6.4f}  "
                    f"{below(s['heldout_below_bound_klinv'], s['bound_klinv'] >= VACUOUS):>10}")
    rows += ["", seeds[0]["statement"] + (" (seed 0; one line per seed in the JSON)"
                                          if len(seeds) > 1 else "")]
    rows.append(joint_sentence(cert))
    parts = cert.get("part_seconds") or {}
    if "seconds" in cert:
        rows.append(f"certify took {cert['seconds']:.1f} s"
                    + (" (" + ", ".join(f"{k} {v:.1f} s" for k, v in parts.items()) + ")"
                       if parts else ""))
    return "\n".join(rows)


def joint_sentence(cert: dict) -> str:
    """What holds together: the headline statements of the file's seeds (and --union windows)
    at `joint_headline_confidence`, and every statement it holds at `joint_confidence`, each
    with its budget summed over seeds and windows (`budget.joint_statements`)."""
    seeds, windows = len(cert["seeds"]), cert.get("union_windows", 1)
    heads = seeds * windows
    scope = f"{seeds} seed{'s' if seeds > 1 else ''}" + (
        f" x {windows} windows" if windows > 1 else "")
    paid = ", ".join(f"{s['name']} {s['budget']:.3g}" for s in cert["joint_statements"]
                     if s["budget"] > 0)
    free = ", ".join(s["name"] for s in cert["joint_statements"] if s["budget"] == 0)
    head = f"the {heads} headline statements hold" if heads > 1 else "the headline holds"
    return (f"Together ({scope}, each at delta {cert['delta']:g}): {head} at once with "
            f"probability >= {cert['joint_headline_confidence']:g}; every statement of this "
            f"file ({paid}"
            + (f"; {free} hold on test_bound_pk's event" if free else "")
            + f") at once with probability >= {cert['joint_confidence']:g}")


CERTIFY_EPILOG = """\
examples:
  pblrl certify runs/default                      # 1000 held-out tasks per seed
  pblrl certify runs/fig2a/pblrl --tasks 2000 --delta 0.05
  pblrl certify runs/default --step 100 --json    # an older checkpoint
  pblrl certify runs/default --all --tasks 200    # every kept checkpoint, same held-out tasks
  pblrl certify runs/default --all --union        # ... each at delta / K: all hold together
  pblrl certify runs/protocol --span 500,1000 --span-samples 100  # spans of your choice
  pblrl certify runs/protocol --joint             # all seeds in one statement

Writes DIR/certificate.json (the latest call) and DIR/certificates/<tasks done>.json (one per
certified checkpoint); `pblrl plot DIR` then marks the held-out cost at each certified meta update
on the bounds figure.
"""


def register(sub, fmt) -> None:
    """`pblrl certify`'s flags."""
    c = sub.add_parser("certify", help="certify the distribution a PB-LRL run learned",
                       description="Restore a run's checkpoint and, per seed, certify the "
                                   "distribution learned at the last meta update (PAC-Bayes + "
                                   "sample convergence on the re-created window, in cost and "
                                   "in return units), check it on fresh held-out tasks, and "
                                   "report the test-set and training-time bounds of the "
                                   "distribution that generated the window "
                                   "(docs/GUARANTEES.md).",
                       epilog=CERTIFY_EPILOG, formatter_class=fmt)
    c.add_argument("dir", metavar="DIR", help="a PB-LRL run directory")
    c.add_argument("--tasks", type=int, default=1000, metavar="M",
                   help="held-out tasks per seed (default %(default)s)")
    c.add_argument("--delta", type=float, metavar="D", help="confidence (default: the run's)")
    which = c.add_mutually_exclusive_group()
    which.add_argument("--step", type=int, metavar="TASKS",
                       help="checkpoint to use (default latest)")
    which.add_argument("--all", action="store_true",
                       help="certify every kept checkpoint past the first meta update (the "
                            "bounds figure then shows the held-out cost at each)")
    c.add_argument("--samples", type=int, default=10, metavar="L",
                   help="fresh thetas of the learned distribution per window task "
                        "(default %(default)s)")
    c.add_argument("--union", action="store_true",
                   help="with --all: every window at delta / K (K = windows certified), so the "
                        "K windows' headline statements hold together with probability "
                        "1 - 2 delta (joint_confidence counts every statement)")
    c.add_argument("--span", default="auto", metavar="auto|n1,n2,...|off",
                   help="span certificates: the last n tasks against the prior in force before "
                        "them, for each n declared here (default auto: N, 2N, 5N, 10N, 20N that "
                        "fit the run), the union paid over them; off: one window only")
    c.add_argument("--span-samples", type=int, default=None, metavar="L",
                   help="fresh thetas of the learned distribution per span task (default 50)")
    c.add_argument("--span-episodes", type=int, default=None, metavar="E",
                   help="zero-shot episodes of each of those thetas (default 1: for a budget "
                        "of L x E episodes, one per theta gives the most independent samples)")
    c.add_argument("--seed-groups", type=flags.seed_groups, default="auto", metavar="G",
                   help="evaluate the seeds in G equal groups from threads, at most one per "
                        "core (default auto: one per core on a CPU; one jitted call keeps "
                        "XLA's CPU runtime near one core)")
    c.add_argument("--joint", action="store_true",
                   help="all seeds together (each at delta / S, S = seeds): the S headline "
                        "statements (x K windows with --all --union) hold together with "
                        "probability 1 - 2 delta; joint_confidence counts every statement")
    c.add_argument("--json", action="store_true",
                   help="print JSON instead of tables: a list with one object per seed (and per "
                        "checkpoint with --all)")
    c.add_argument("--cache-dir", metavar="DIR", help="persistent JAX compilation cache")
    c.set_defaults(main=main)


def main(a) -> int:
    from pblrl_jax.runs import compilation_cache, rundir

    compilation_cache.setup(a.cache_dir)
    if a.union and not a.all:
        from pblrl_jax.runs.errors import ConfigError

        raise ConfigError("--union applies to --all (one checkpoint is one window: K = 1)")
    spans = parse_spans(a.span)
    opts = dict(n_tasks=a.tasks, delta=a.delta, samples=a.samples, spans=spans,
                span_samples=a.span_samples, span_episodes=a.span_episodes, joint=a.joint,
                seed_groups=a.seed_groups)
    if a.all:
        certs = certify_all(a.dir, union=a.union, **opts)
    else:
        certs = [certify_dir(a.dir, step=a.step, **opts)]
    if a.json:
        print(rundir.to_json([s for c in certs for s in c["seeds"]]))
    else:
        print("\n\n".join(format_certificate(c) for c in certs))
        print(f"written to {os.path.join(a.dir, rundir.CERTIFICATE_FILE)} and "
              f"{os.path.join(a.dir, rundir.CERTIFICATES_DIR)}/")
    return 0
