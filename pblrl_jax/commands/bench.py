"""`pblrl bench`: throughput of each task family, its loop, and its compile times.

Per family it measures
  1. bare env steps/s: the family env's `step` (gymnax's, auto-resetting) in a jitted `lax.scan`
     vmapped over a batch, random actions; beside it a reference where one is installed: gymnax's
     own CartPole-v1 in the same scan (cartpole-*), or gymnasium's env stepped one at a time from
     a Python loop (LunarLander-v3 on Box2D, Swimmer-v5 on MuJoCo), "n/a" when not installed;
  2. the lifelong loop at each seed count, each in a fresh subprocess so that its peak RSS and
     CPU% are its own: env steps/s (steps taken / run seconds, `experiment.summarize`'s
     `env_steps_per_s_taken`) and tasks/s (tasks of one seed per second, S seeds together);
  3. compile time, cold and warm: the smallest config (fewest seeds, one chunk of one task, or
     of one block of `parallel_tasks` tasks) in two
     fresh subprocesses sharing a persistent compilation cache in a fresh temporary directory;
     the first compiles (cold), the second loads (warm). For the warm one also the wall time
     from its launch to its first task finished (interpreter start, imports, trainer build,
     cache load, that one chunk): the "warm start to first task" figure, whose target is
     <= 5 s for the default config;
  4. a roofline: the machine's measured peak (a large jitted f32 matmul, timed before and after
     the families, so its drift says how steady the host was: the fixed reference workload every
     other figure can be read against), the FLOPs per env step the policy needs (`mlp_flops`:
     one forward to act, one backward for the score-function gradient), and each loop run's
     achieved FLOP/s and fraction of the peak.

The config is `Config`'s defaults with `--method`, or an experiment YAML (`--config`, as
`pblrl run` takes it; its seeds / tasks / chunk / seed_groups are the bench's own flags) with
`--set` overrides; its task arguments (env_kwargs) apply to its own env only, other families take
their defaults.

A worker is `python -m pblrl_jax.commands.bench --worker JSON`: it prints one JSON line.
"""

from __future__ import annotations

import time

# A worker's start, taken before any heavy import: its "start to first task" counts from here.
_T0 = time.time()

import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from typing import Callable, Optional, Sequence  # noqa: E402

from pblrl_jax.runs.errors import ConfigError, PblrlError  # noqa: E402
from pblrl_jax.runs.runformat import RUN_DEFAULTS  # noqa: E402

DEFAULT_ENVS = ("cartpole-goal",)
TARGET_WARM_START_S = 5.0  # for the default config (Config(), cartpole-goal)
SOURCE = "pblrl bench"  # names the config in error messages when no --config is given

# The sizes of a loop and of the bare-step scan. They suit CartPole; a slow family declares
# smaller ones in its `BenchHints.sizes` (envs/family.py), as it declares its reference and its
# target; flags override both.
BASE = {"env_batch": 1024, "env_steps": 300, "reps": 5, "gym_steps": 3000,
        "seeds": (1, 10, 100), "tasks": 20}
# --quick (tests): one seed count, two tasks in chunks of one, small batches; caps on the sizes
# above.
QUICK = {"env_batch": 64, "env_steps": 50, "reps": 2, "gym_steps": 200, "tasks": 2}
# The peak's matmul size: n x n by n x n, 2 n^3 FLOPs (2048: 17 GFLOP, ~0.1-0.5 s on 2 cores).
PEAK_N, PEAK_N_QUICK, PEAK_REPS = 2048, 256, 5
RUN_KEYS = tuple(RUN_DEFAULTS)  # the run keys of a YAML, which the bench's own flags set


class WorkerFailed(PblrlError):
    """A measuring subprocess crashed (not a user error)."""

    exit_code = 1


@dataclasses.dataclass(frozen=True)
class FamilyPlan:
    """What to measure for one family."""

    env: str
    doc: dict  # the experiment mapping of this family's config (env set, run keys dropped)
    env_batch: int
    env_steps: int
    reps: int
    gym_steps: int
    seeds: tuple
    tasks: int
    chunk: int
    unit: int = 1  # the config's parallel_tasks: tasks and chunks are multiples of it
    reference: Optional[tuple] = None  # the family's (library, env id), `BenchHints.reference`
    task_seconds: Optional[tuple] = None  # (seeds, s per task), `BenchHints.task_seconds`


@dataclasses.dataclass(frozen=True)
class Plan:
    families: tuple  # FamilyPlan, in the order given
    source: str  # the --config path, or SOURCE
    seed_groups: object  # int >= 1 or "auto"
    cache_dir: Optional[str]  # the loop runs' persistent cache (None: the default; "off")
    quick: bool


# ---------------------------------------------------------------------------------------------
# Flags -> plan (no JAX work beyond validating the config)


def split_names(values: Optional[Sequence[str]]) -> list:
    """--env values, each possibly a comma-separated list, flattened in order without repeats."""
    out = []
    for v in values or ():
        for name in v.split(","):
            name = name.strip()
            if name and name not in out:
                out.append(name)
    return out


def parse_seed_groups(text) -> object:
    """"auto" (also for None: as `pblrl run`) or an integer >= 1 (`seed_groups.parse`)."""
    from pblrl_jax.runs import seed_groups

    g = seed_groups.AUTO if text is None else seed_groups.parse(text)
    if g is None:
        raise ConfigError(f"--seed-groups {text!r} is invalid: allowed an integer >= 1 or auto")
    return g


def base_doc(config_path: Optional[str], overrides: Sequence[str] = (),
              method: Optional[str] = None) -> dict:
    """The experiment mapping every family's config starts from: the YAML (or nothing), `--set`
    applied, `--method` set; the run keys dropped (the bench's own flags set those)."""
    from pblrl_jax.runs import experiment_file as yaml_config

    doc = yaml_config.read_yaml(config_path) if config_path else {}
    doc = yaml_config.apply_overrides(doc, overrides)
    if method is not None:
        doc["method"] = method
    return {k: v for k, v in doc.items() if k not in RUN_KEYS}


def family_doc(doc: dict, env: str) -> dict:
    """`doc` for family `env`. Task arguments belong to the doc's own env (default
    cartpole-goal): for another family they are dropped, as they would not apply."""
    from pblrl_jax.core.config import Config
    from pblrl_jax.runs.experiment_file import ENV_KWARG_KEYS

    out = dict(doc, env=env)
    if doc.get("env", Config.env) != env:
        for k in ("env_kwargs",) + ENV_KWARG_KEYS:
            out.pop(k, None)
    return out


def run_spec_of(doc: dict, source: str):
    """The one `RunSpec` an experiment mapping describes (plug-ins imported); a method list or a
    sweep is refused."""
    from pblrl_jax.runs import experiment_file as yaml_config

    if isinstance(doc.get("method"), list):
        raise ConfigError(f"{source}: method={doc['method']!r} is a list: pblrl bench measures "
                          "one config (pick one with --method M)")
    if doc.get("sweep") is not None:
        raise ConfigError(f"{source}: a sweep is several configs: pblrl bench measures one "
                          "(--set sweep=null drops it)")
    return yaml_config.parse(doc, source=source).runs[0]


def _positive(flag: str, v) -> None:
    if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
        raise ConfigError(f"{flag} {v!r} is invalid: allowed an integer >= 1")


def sizes(family_sizes, quick: bool, given: dict) -> dict:
    """A family's sizes: BASE, then the family's own (`BenchHints.sizes`, (key, value) pairs),
    then --quick's caps (one seed count: the fewest), then the flags given (not None) win."""
    s = {**BASE, **dict(family_sizes)}
    if quick:
        s.update({k: min(v, s[k]) for k, v in QUICK.items()})
        s["seeds"] = (min(s["seeds"]),)
    s.update({k: (tuple(v) if k == "seeds" else v) for k, v in given.items() if v is not None})
    return s


def make_plan(envs: Optional[Sequence[str]] = None, *, method: Optional[str] = None,
              config_path: Optional[str] = None, overrides: Sequence[str] = (),
              seeds: Optional[Sequence[int]] = None, tasks: Optional[int] = None,
              chunk: Optional[int] = None, seed_groups=None, env_batch: Optional[int] = None,
              env_steps: Optional[int] = None, quick: bool = False,
              cache_dir: Optional[str] = None) -> Plan:
    """Validates the flags (one-line `ConfigError`s naming the value and what is allowed) and
    every family's config; None means the default (see `sizes`)."""
    from envs import registry
    from pblrl_jax.runs import seed_groups as seed_groups_mod

    for flag, v in (("--tasks", tasks), ("--chunk", chunk), ("--env-batch", env_batch),
                    ("--env-steps", env_steps)):
        _positive(flag, v)
    for s in seeds or ():
        _positive("--seeds", s)
    groups = parse_seed_groups(seed_groups)
    source = config_path or SOURCE
    doc = base_doc(config_path, overrides, method)
    run_spec_of(doc, source)  # checks the values and imports the plug-ins (their families)
    names = split_names(envs) or [doc.get("env", DEFAULT_ENVS[0])]
    allowed = registry.names()
    for name in names:
        if not registry.is_known(name):  # a registered name, gymnax/<id> or brax/<name>
            raise ConfigError(f"--env {name!r} is invalid: allowed one or more of {allowed}, "
                              "gymnax/<id> or brax/<name>")
    given = {"seeds": seeds, "tasks": tasks, "env_batch": env_batch, "env_steps": env_steps}
    fams = []
    for name in names:
        fs = family_doc(doc, name)
        config = run_spec_of(fs, f"{source} [env={name}]").config
        unit, hints = config.parallel_tasks, _family(config).bench
        sz = sizes(hints.sizes, quick, given)
        # parallel_tasks B runs tasks in blocks of B: a family's default task count and chunk
        # are rounded up to blocks; a --tasks or --chunk that is not a multiple is refused.
        for flag, v in (("--tasks", tasks), ("--chunk", chunk)):
            if v is not None and v % unit:
                raise ConfigError(f"{flag}={v} is invalid for {name}: the config's "
                                  f"parallel_tasks={unit} needs a multiple of {unit}")
        n_tasks = -(-sz["tasks"] // unit) * unit
        for n in sz["seeds"]:  # each loop run's G, refused here when it does not divide
            try:
                seed_groups_mod.resolve(groups, n, "--seed-groups")
            except ValueError as e:
                raise ConfigError(f"{e} (with --seeds {n} for {name})") from None
        fams.append(FamilyPlan(env=name, doc=fs, env_batch=sz["env_batch"],
                               env_steps=sz["env_steps"], reps=sz["reps"],
                               gym_steps=sz["gym_steps"], seeds=tuple(sz["seeds"]),
                               tasks=n_tasks,
                               chunk=min(chunk or (unit if quick else n_tasks), n_tasks),
                               unit=unit, reference=hints.reference,
                               task_seconds=hints.task_seconds))
    return Plan(families=tuple(fams), source=source, seed_groups=groups, cache_dir=cache_dir,
                quick=quick)


# ---------------------------------------------------------------------------------------------
# 1. Bare env stepping


def scan_steps_per_s(env, params, action_kind: str, action_dim: int, batch: int, steps: int,
                     reps: int) -> dict:
    """Env steps/s of `env.step` (auto-reset) in a jitted lax.scan of `steps` steps vmapped over
    `batch` envs (one task's `params`), uniform random actions; the mean over `reps` calls after
    a compiling one. Returns {batch, steps, reps, compile_s, steps_per_s}."""
    import jax
    import jax.numpy as jnp

    def actions(key):
        if action_kind == "discrete":
            return jax.random.randint(key, (batch,), 0, action_dim)
        return jax.random.uniform(key, (batch, action_dim), jnp.float32, -1.0, 1.0)

    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(key):
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, batch), params)

        def body(carry, t):
            state, acc = carry
            # Fresh keys every step, so neither the actions nor auto-reset's draw can be hoisted.
            ka, ks = jax.random.split(jax.random.fold_in(key, t))
            _, state, r, _, _, _ = step(jax.random.split(ks, batch), state, actions(ka), params)
            return (state, acc + r.sum()), None

        (_, acc), _ = jax.lax.scan(body, (state, jnp.float32(0.0)), jnp.arange(steps))
        return acc

    f = jax.jit(run)
    t0 = time.perf_counter()
    f(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(reps):
        f(jax.random.PRNGKey(i + 1)).block_until_ready()
    dt = (time.perf_counter() - t0) / reps
    return {"batch": batch, "steps": steps, "reps": reps, "compile_s": compile_s,
            "steps_per_s": batch * steps / dt}


def peak_flops(n: int = PEAK_N, reps: int = PEAK_REPS) -> dict:
    """The machine's measured f32 peak: FLOP/s of a jitted `x @ y` (x, y: f32[n, n], 2 n^3
    FLOPs), the best of `reps` timed calls after a compiling one (the best, because a peak is
    what the machine can do, and a slower call only says something else was running).
    Returns {n, reps, flops_per_s, mean_flops_per_s}."""
    import jax
    import jax.numpy as jnp

    kx, ky = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.normal(kx, (n, n), jnp.float32)
    y = jax.random.normal(ky, (n, n), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    f(x, y).block_until_ready()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(x, y).block_until_ready()
        times.append(time.perf_counter() - t0)
    flop = 2.0 * n ** 3
    return {"n": n, "reps": reps, "flops_per_s": flop / min(times),
            "mean_flops_per_s": flop * reps / sum(times)}


def mlp_flops(obs_dim: int, hidden: Sequence[int], out_dim: int) -> dict:
    """FLOPs of the policy MLP for one observation (the activations' few FLOPs not counted):
    `forward`, each dense layer a -> b 2 a b multiply-adds and b bias adds; `backward`, the
    weights' and biases' gradients (2 a b + b per layer) and the inputs' (2 a b, all layers but
    the first: the observation's gradient is not needed); `per_env_step`, their sum, the least a
    step needs here: every episode of a task feeds a score-function gradient (the cost's w.r.t.
    (mu, sigma), fine-tuning's w.r.t. theta), so each step is acted on once and differentiated
    once."""
    dims = [obs_dim, *hidden, out_dim]
    layers = list(zip(dims[:-1], dims[1:]))
    fwd = sum(2 * a * b + b for a, b in layers)
    bwd = sum(2 * a * b + b for a, b in layers) + sum(2 * a * b for a, b in layers[1:])
    return {"forward": fwd, "backward": bwd, "per_env_step": fwd + bwd}


def roofline(peak: float, flop_per_step: float, env_steps_per_s: float) -> dict:
    """A loop run against the machine's peak: achieved FLOP/s (env steps/s x FLOPs per step)
    and its fraction of `peak`."""
    achieved = env_steps_per_s * flop_per_step
    return {"achieved_flops_per_s": achieved, "fraction_of_peak": achieved / peak}


def _family(config):
    """The config's task family (its env at the config's horizon and task arguments)."""
    import envs

    return envs.make(config.env, max_steps=config.horizon, **config.env_kwargs_dict)


def ours_env_step(fp: FamilyPlan, config) -> dict:
    """`scan_steps_per_s` of family `fp.env` at the config's horizon and task arguments, on one
    task drawn with key 0."""
    import jax

    fam = _family(config)
    params = fam.sample_params(jax.random.PRNGKey(0))
    return scan_steps_per_s(fam.env, params, fam.action_kind, fam.action_dim, fp.env_batch,
                            fp.env_steps, fp.reps)


def gymnasium_steps_per_s(env_id: str, steps: int) -> dict:
    """Env steps/s of gymnasium's `env_id`, one env stepped from a Python loop with random actions
    (drawn beforehand), reset when it terminates. Raises when it is not installed."""
    import gymnasium as gym

    g = gym.make(env_id).unwrapped  # no TimeLimit / checker wrappers: the bare step
    g.reset(seed=0)
    g.action_space.seed(0)
    acts = [g.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for i, a in enumerate(acts):
        _, _, term, trunc, _ = g.step(a)
        if term or trunc:
            g.reset(seed=i + 1)
    dt = time.perf_counter() - t0
    g.close()
    return {"batch": 1, "steps": steps, "steps_per_s": steps / dt}


def reference_env_step(fp: FamilyPlan) -> dict:
    """The family's reference (`BenchHints.reference`): {name, steps_per_s (None: n/a), note,
    ...}."""
    if fp.reference is None:
        return {"name": None, "steps_per_s": None, "note": "no reference for this family"}
    lib, env_id = fp.reference
    try:
        if lib == "gymnax":
            import gymnax

            env, params = gymnax.make(env_id)
            space = env.action_space(params)
            out = scan_steps_per_s(env, params, "discrete", int(space.n), fp.env_batch,
                                   fp.env_steps, fp.reps)
            note = f"{fp.env_batch} envs x {fp.env_steps} steps, same scan"
        else:
            out = gymnasium_steps_per_s(env_id, fp.gym_steps)
            note = "1 env, Python loop"
    except Exception as e:  # not installed (gymnasium, Box2D, mujoco) or broken: n/a
        why = " ".join(str(e).split())[:120] or type(e).__name__
        return {"name": f"{lib} {env_id}", "steps_per_s": None, "note": f"n/a: {why}"}
    return {"name": f"{lib} {env_id}", **out, "note": note}


# ---------------------------------------------------------------------------------------------
# 2 and 3. The loop, in subprocesses


def worker(payload: dict) -> dict:
    """Runs payload's config ({doc, source, seeds, tasks, chunk, seed_groups, cache_dir}) for
    `tasks` tasks in this process; returns its figures, times as seconds since `_T0` (this
    process's start) and the first task's end as an absolute `time.time()`."""
    import jax
    import jax.numpy as jnp

    from pblrl_jax.runs import compilation_cache, driver, experiment
    from pblrl_jax.runs import seed_groups, start

    t_imported = time.time()
    cache = compilation_cache.setup(payload.get("cache_dir"))
    spec = run_spec_of(payload["doc"], payload["source"])
    cfg, n, tasks = spec.config, payload["seeds"], payload["tasks"]
    trainer = start.make_trainer(spec)
    state = jax.block_until_ready(trainer.init(jnp.arange(n)))
    t_built = time.time()
    groups = payload["seed_groups"]
    groups = seed_groups.resolve(groups, n)
    marks = {}

    def on_compile(k, dt):  # the last call comes right before the first chunk runs
        marks["run_t0"] = time.perf_counter()
        marks["run_r0"] = resource.getrusage(resource.RUSAGE_SELF)

    def on_chunk(st, done, m, dt):
        marks.setdefault("first_task_at", time.time())

    t0 = time.perf_counter()
    out = driver.run_chunks(trainer, state, cfg, tasks, min(payload["chunk"], tasks),
                            on_compile=on_compile, on_chunk=on_chunk, seed_groups=groups)
    t1, r1 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    res = experiment.Results(config=cfg, metrics=out.metrics, n_seeds=n, n_tasks=tasks,
                             wall_s=t1 - t0, compile_s=out.compile_s, state=out.state)
    s = experiment.summarize(res)
    r0 = marks["run_r0"]
    cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
    return {
        "seeds": n, "tasks": tasks, "chunk": min(payload["chunk"], tasks), "seed_groups": groups,
        "env_steps_per_s_taken": s["env_steps_per_s_taken"], "tasks_per_s": s["tasks_per_s"],
        "env_steps_taken": s["env_steps_taken"], "run_s": s["run_s"],
        "compile_s": s["compile_s"],
        "cpu_percent": 100.0 * cpu / max(t1 - marks["run_t0"], 1e-9),
        "cpu_percent_process": 100.0 * (r1.ru_utime + r1.ru_stime) / max(time.time() - _T0,
                                                                          1e-9),
        "peak_rss_mib": r1.ru_maxrss / 1024.0,  # KiB on Linux
        "import_s": t_imported - _T0, "build_s": t_built - t_imported,
        "started_at": _T0, "first_task_at": marks["first_task_at"],
        "cache": cache, "backend": jax.default_backend(),
    }


def _package_root() -> str:
    """The checkout (or site-packages) folder holding pblrl_jax/ and envs/."""
    return os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def spawn(payload: dict) -> dict:
    """`worker(payload)` in a fresh interpreter; adds `start_to_first_task_s` (from the launch
    here to its first task finished) and `interpreter_s` (launch to the worker's `_T0`)."""
    env = dict(os.environ)
    # The worker imports this checkout's packages (pblrl_jax, envs) even when not installed.
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_package_root(), env.get("PYTHONPATH"))
                                        if p)
    cmd = [sys.executable, "-m", "pblrl_jax.commands.bench", "--worker", json.dumps(payload)]
    launched = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode or not lines:
        err = [ln for ln in p.stderr.splitlines() if ln.strip()]
        last = err[-1] if err else "(no output)"
        if p.returncode == 2 and last.startswith("error: "):
            raise ConfigError(last[len("error: "):])
        raise WorkerFailed(f"bench worker ({payload['doc'].get('env')}, {payload['seeds']} "
                           f"seeds) failed with exit status {p.returncode}: {last}")
    out = json.loads(lines[-1])
    out["interpreter_s"] = out["started_at"] - launched
    out["start_to_first_task_s"] = out["first_task_at"] - launched
    return out


def loop_runs(fp: FamilyPlan, plan: Plan, cache_dir: Optional[str],
              say: Callable[[str], None]) -> list:
    """The loop at each of `fp.seeds`, one subprocess each, with the persistent cache
    `cache_dir` (None: the default one)."""
    out = []
    for n in fp.seeds:
        say(f"{fp.env}: loop, {n} seed(s) x {fp.tasks} tasks (chunk {fp.chunk})")
        out.append(spawn({"doc": fp.doc, "source": plan.source, "seeds": n, "tasks": fp.tasks,
                          "chunk": fp.chunk, "seed_groups": plan.seed_groups,
                          "cache_dir": cache_dir}))
    return out


def compile_runs(fp: FamilyPlan, plan: Plan, cache_dir: str,
                 say: Callable[[str], None]) -> dict:
    """Cold then warm: the fewest seeds, one chunk of one task (one block of parallel_tasks),
    twice, sharing the persistent
    compilation cache `cache_dir` (empty before the cold run)."""
    n = min(fp.seeds)
    payload = {"doc": fp.doc, "source": plan.source, "seeds": n, "tasks": fp.unit,
               "chunk": fp.unit, "seed_groups": plan.seed_groups,
               "cache_dir": cache_dir}
    say(f"{fp.env}: compile, cold ({n} seed(s), one chunk of {fp.unit} task(s), empty cache)")
    cold = spawn(payload)
    say(f"{fp.env}: compile, warm (the same, cache filled)")
    warm = spawn(payload)
    keep = ("compile_s", "start_to_first_task_s", "interpreter_s", "import_s", "build_s",
            "peak_rss_mib")
    return {"seeds": n, "tasks": fp.unit, "chunk": fp.unit,
            "cold_s": cold["compile_s"], "warm_s": warm["compile_s"],
            "cold_start_to_first_task_s": cold["start_to_first_task_s"],
            "warm_start_to_first_task_s": warm["start_to_first_task_s"],
            "cold": {k: cold[k] for k in keep}, "warm": {k: warm[k] for k in keep}}


def is_default_config(config) -> bool:
    """Whether `config` is `Config()` (the config the warm-start target is set for)."""
    from pblrl_jax.core.config import Config

    return config.to_dict() == Config().to_dict()


@contextlib.contextmanager
def stdout_to_stderr():
    """Within it, what is written to stdout goes to stderr, at the file-descriptor level too:
    libraries print while importing (MuJoCo's MJX: "Failed to import warp"), and `--json`'s
    stdout must hold the JSON object alone."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # pragma: no cover - no fd 1
        saved = None
    try:
        if saved is not None:
            os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def bench(plan: Plan, say: Callable[[str], None] = lambda msg: None) -> dict:
    """Every figure of every family in `plan`, as one JSON-able mapping."""
    import jax

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    result = {"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
              "devices": len(jax.devices()), "cores": cores,
              "load_avg_1m": os.getloadavg()[0], "jax": jax.__version__,
              "seed_groups": plan.seed_groups, "quick": plan.quick, "families": {}}
    n_peak = PEAK_N_QUICK if plan.quick else PEAK_N
    say(f"machine peak: f32 matmul {n_peak} x {n_peak}")
    result["peak"] = {"before": peak_flops(n_peak)}
    for fp in plan.families:
        config = run_spec_of(fp.doc, plan.source).config
        say(f"{fp.env}: bare env step, {fp.env_batch} envs x {fp.env_steps} steps")
        ours = ours_env_step(fp, config)
        say(f"{fp.env}: reference env step")
        ref = reference_env_step(fp)
        tmp = tempfile.mkdtemp(prefix="pblrl-bench-cache-")
        try:
            comp = compile_runs(fp, plan, tmp, say)
            # --quick's loop run (one seed count, chunks of 1 task) is the compile runs' program:
            # it loads from their cache, one compile in all. Otherwise the usual cache.
            loops = loop_runs(fp, plan, tmp if plan.quick and plan.cache_dir is None
                              else plan.cache_dir, say)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        fam = _family(config)
        flops = mlp_flops(fam.obs_dim, config.hidden, fam.action_dim)
        peak = result["peak"]["before"]["flops_per_s"]
        for r in loops:
            r["roofline"] = roofline(peak, flops["per_env_step"], r["env_steps_per_s_taken"])
            r["s_per_task"] = 1.0 / r["tasks_per_s"]
            target = fp.task_seconds is not None and r["seeds"] == fp.task_seconds[0]
            r["target_s_per_task"] = fp.task_seconds[1] if target else None
            r["meets_target"] = r["s_per_task"] <= fp.task_seconds[1] if target else None
        default = is_default_config(config)
        comp["target_s"] = TARGET_WARM_START_S if default else None
        comp["meets_target"] = (comp["warm_start_to_first_task_s"] <= TARGET_WARM_START_S
                                if default else None)
        result["families"][fp.env] = {
            "config": config.to_dict(), "seeds": list(fp.seeds), "tasks": fp.tasks,
            "chunk": fp.chunk, "env_step": {"ours": ours, "reference": ref},
            "loop": loops, "compile": comp, "flops": flops}
    say(f"machine peak again: f32 matmul {n_peak} x {n_peak}")
    result["peak"]["after"] = peak_flops(n_peak)
    result["load_avg_1m_end"] = os.getloadavg()[0]
    return result


# ---------------------------------------------------------------------------------------------
# The table


def fmt_rate(x: Optional[float]) -> str:
    """12345678 -> '12.3M', 45200 -> '45.2k', 93.6 -> '93.6'; None -> 'n/a'."""
    if x is None or not math.isfinite(x):
        return "n/a"
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.3g}{suffix}"
    return f"{x:.3g}"


def family_rows(name: str, fam: dict) -> list:
    """(what, ours, reference) rows of one family."""
    ours, ref = fam["env_step"]["ours"], fam["env_step"]["reference"]
    if ref["name"] is None:
        ref_text = "n/a (no reference)"
    elif ref["steps_per_s"] is None:
        ref_text = f"n/a ({ref['name']}: {ref['note'][len('n/a: '):]})"
    else:
        ref_text = f"{fmt_rate(ref['steps_per_s'])} {ref['name']} ({ref['note']})"
    rows = [(f"env steps/s, bare step ({ours['batch']} envs x {ours['steps']} steps)",
             fmt_rate(ours["steps_per_s"]), ref_text)]
    for r in fam["loop"]:
        g = r["seed_groups"]
        who = f"{r['seeds']} seed{'s' if r['seeds'] > 1 else ''}" + (
            f", {g} groups" if g != 1 else "")
        target = "-"
        if r.get("target_s_per_task") is not None:
            target = (f"{r['s_per_task']:.3g} s per task; target <= {r['target_s_per_task']:g} "
                      "s: " + ("met" if r["meets_target"] else "MISSED"))
        rows += [(f"loop env steps/s, {who}", fmt_rate(r["env_steps_per_s_taken"]), "-"),
                 (f"loop tasks/s, {who}", fmt_rate(r["tasks_per_s"]), target),
                 (f"loop peak RSS, {who}", f"{r['peak_rss_mib']:.0f} MiB", "-"),
                 (f"loop CPU (run phase), {who}", f"{r['cpu_percent']:.0f}%", "-")]
        if "roofline" in r:
            rl = r["roofline"]
            rows.append((f"loop FLOP/s, {who}", fmt_rate(rl["achieved_flops_per_s"]),
                         f"{100 * rl['fraction_of_peak']:.2g}% of the machine's peak"))
    if "flops" in fam:
        rows.insert(1, ("policy FLOPs per env step (forward + backward)",
                        fmt_rate(fam["flops"]["per_env_step"]),
                        f"forward {fmt_rate(fam['flops']['forward'])}"))
    c = fam["compile"]
    target = "-"
    if c["target_s"] is not None:  # a miss is said, not left for the reader to compare
        target = (f"target <= {c['target_s']:g} s: "
                  + ("met" if c["meets_target"] else "MISSED"))
    rows += [(f"compile, cold ({c['seeds']} seed(s), chunk of {c['chunk']} task(s))", f"{c['cold_s']:.1f} s",
              "-"),
             ("compile, warm (persistent cache)", f"{c['warm_s']:.1f} s", "-"),
             ("warm start to first task", f"{c['warm_start_to_first_task_s']:.1f} s", target)]
    return rows


def format_report(result: dict) -> str:
    """One table per family: what, ours, reference."""
    head = (f"{result['backend']} ({result['device']}, {result['devices']} device(s)), "
            f"{result['cores']} cores, load {result['load_avg_1m']:.1f} -> "
            f"{result['load_avg_1m_end']:.1f}; jax {result['jax']}")
    blocks = [head]
    if "peak" in result:  # the fixed reference workload, before and after: the host's drift
        b, a = result["peak"]["before"], result["peak"].get("after")
        line = (f"machine peak (f32 matmul {b['n']} x {b['n']}, best of {b['reps']}): "
                f"{fmt_rate(b['flops_per_s'])}FLOP/s before")
        if a is not None:
            line += (f", {fmt_rate(a['flops_per_s'])}FLOP/s after "
                     f"({100 * (a['flops_per_s'] / b['flops_per_s'] - 1):+.0f}%)")
        blocks.append(line)
    for name, fam in result["families"].items():
        c = fam["config"]
        kw = ", ".join(f"{k}={v}" for k, v in c["env_kwargs"].items())
        title = (f"{name}({kw}): method {c['method']}, horizon {c['horizon']}, "
                 f"{c['cost_episodes']}+{c['finetune_episodes']} episodes/task, "
                 f"{fam['tasks']} tasks (chunk {fam['chunk']}) per loop run")
        rows = [("what", "ours", "reference")] + family_rows(name, fam)
        w0 = max(len(r[0]) for r in rows)
        w1 = max(len(r[1]) for r in rows)
        lines = [title] + [f"  {a:<{w0}}  {b:>{w1}}  {c_}" for a, b, c_ in rows]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


# ---------------------------------------------------------------------------------------------


def _worker_main(argv: Sequence[str]) -> int:
    if len(argv) != 2 or argv[0] != "--worker":
        print("usage: python -m pblrl_jax.commands.bench --worker JSON (run by `pblrl bench`)",
              file=sys.stderr)
        return 2
    try:
        out = worker(json.loads(argv[1]))
    except PblrlError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1:]))


BENCH_EPILOG = """\
examples:
  pblrl bench                                     # cartpole-goal: 1, 10, 100 seeds x 20 tasks
  pblrl bench --env cartpole-goal cartpole-mass --seeds 1 10 --json
  pblrl bench --env lunarlander-goal --seed-groups auto   # slow families: only when asked
  pblrl bench --config experiments/fig2a.yaml --method maml --tasks 50
  pblrl bench --quick --json                      # a smoke test (one compile in all)

Each loop run and each compile run is a fresh subprocess (its own peak RSS and CPU%). Timings
vary with the machine's load (the table's header gives the load average).
"""


def register(sub, fmt) -> None:
    """`pblrl bench`'s flags."""
    b = sub.add_parser("bench", help="throughput per task family: env steps, loop, compile",
                       description="Measure, per task family: bare env steps/s against a "
                                   "reference (gymnax / gymnasium) where installed; the loop's "
                                   "env steps/s, tasks/s, peak RSS and CPU% at each seed count "
                                   "(a subprocess each); compile time cold and warm, and the "
                                   "warm start to the first task (docs/RUNNER.md).",
                       epilog=BENCH_EPILOG, formatter_class=fmt)
    b.add_argument("--env", action="extend", nargs="+", metavar="NAME",
                   help="task families (repeatable, or comma-separated; default cartpole-goal, "
                        "or the --config's env)")
    b.add_argument("--method", metavar="M", help="method (default pblrl, or the --config's)")
    b.add_argument("--config", metavar="CONFIG",
                   help="experiment YAML for the config (its seeds/tasks/chunk are ignored)")
    b.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE", help="override a config key, as in `pblrl run`")
    b.add_argument("--seeds", type=int, nargs="+", metavar="S",
                   help="seed counts of the loop runs (default 1 10 100)")
    b.add_argument("--tasks", type=int, metavar="T", help="tasks per loop run (default 20)")
    b.add_argument("--chunk", type=int, metavar="K", help="tasks per jitted call (default T)")
    b.add_argument("--seed-groups", metavar="G",
                   help="seed groups of the loop runs, an integer or auto (default auto, as pblrl "
                        "run; an integer must divide every seed count)")
    b.add_argument("--env-batch", type=int, metavar="B",
                   help="envs of the bare-step scan (default 1024; fewer for slow families)")
    b.add_argument("--env-steps", type=int, metavar="N",
                   help="steps of the bare-step scan (default 300)")
    b.add_argument("--quick", action="store_true",
                   help="one seed count (the fewest), 2 tasks in chunks of 1, small batches "
                        "(for tests)")
    b.add_argument("--json", action="store_true",
                   help="print one JSON object with every figure instead of tables")
    b.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    b.add_argument("--cache-dir", metavar="DIR",
                   help="persistent compilation cache of the loop runs (default as `pblrl run`; "
                        "'off' disables it); cold/warm compile always use a fresh one")
    b.set_defaults(main=main)


def main(a) -> int:
    from pblrl_jax.runs import console, rundir

    def say(msg: str) -> None:
        if not a.quiet:
            print(f"pblrl bench: {msg}", file=sys.stderr, flush=True)

    with stdout_to_stderr():  # libraries print on import; stdout holds the report alone
        plan = make_plan(a.env, method=a.method, config_path=a.config,
                               overrides=a.overrides, seeds=a.seeds, tasks=a.tasks,
                               chunk=a.chunk, seed_groups=a.seed_groups, env_batch=a.env_batch,
                               env_steps=a.env_steps, quick=a.quick, cache_dir=a.cache_dir)
        result = bench(plan, say=say)
    console.result(rundir.to_json(result) if a.json else format_report(result))
    return 0
