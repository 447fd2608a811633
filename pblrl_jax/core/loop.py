"""The lifelong loop: `lax.scan` over tasks, `vmap` over seeds, one `jit` per configuration.

`make_train(config)` returns a `Trainer`:
  - `init(seed_ids: i32[S], cfg) -> LoopState` (leading axis S); seed i's stream depends only on
    (config.seed, i) (`seed_key`), so a seed gives the same result whatever S it is run with;
  - `run_chunk(state, cfg, n_tasks) -> (state, metrics)`, jitted, vmapped over seeds, with `cfg`
    the `Config` pytree (`config.traced(config)`: its traced leaves as f32 arrays) and `n_tasks`
    static. Metrics have shape [S, n_tasks, ...];
  - `run_chunk_grid(state, cfg, n_tasks)`: the same over a grid of G configs (state [G, S],
    `cfg` leaves [G], `config.stack`; metrics [G, S, n_tasks, ...]), one compiled call.
A config's static fields are the structure of the pytree, so `cfg` must have the trainer's
static fields (`check_config`). Task t's randomness is `fold_in(seed key, t)`, and the whole
per-task computation sits inside the scan body, so T tasks in chunks of K give bit-identical
metrics to one chunk of T.

With `config.parallel_tasks` B > 1 the scan is over blocks of B tasks: each block's tasks get
the same keys and env params as in the sequential loop, their `task_work` runs vmapped from the
state at the block's start, and their `task_fold`s then run in task order (a scan of B). A
window of N tasks is a whole number of blocks (config validation), so the state that the work
reads (P, or MAML's phi) is the one the sequential loop would read: the metrics equal the
sequential loop's up to float rounding (vmapped over B, XLA vectorises differently). Chunks
must then be multiples of B.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

import envs
from pblrl_jax.core import methods
from pblrl_jax.core.config import Config, traced
from pblrl_jax.core.methods.common import MethodContext
from pblrl_jax.core.policy import make_policy


INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


@struct.dataclass
class LoopState:
    """Per-seed loop state. `key` is raw uint32[2] key data (checkpoint-friendly)."""

    key: jax.Array
    task_index: jax.Array  # i32[]
    method: object


def seed_key(config_seed: int, seed_id) -> jax.Array:
    """The root key of seed `seed_id` of a run whose `config.seed` is `config_seed`."""
    return jax.random.fold_in(jax.random.PRNGKey(config_seed), seed_id)


def task_keys(loop_key: jax.Array, task_index) -> tuple[jax.Array, jax.Array]:
    """(k_task, k_step) of task `task_index`: k_task draws the task's env params, k_step the
    method's randomness. Tools that re-create a window's tasks (certify) use the same keys."""
    k_task, k_step = jax.random.split(jax.random.fold_in(loop_key, task_index))
    return k_task, k_step


@dataclasses.dataclass(frozen=True, eq=False)
class Trainer:
    config: Config
    family: envs.TaskFamily
    context: MethodContext
    init: Callable
    run_chunk: Callable
    run_chunk_grid: Callable
    task: Callable  # the un-jitted, un-vmapped single-seed task step (for tests and tools)

    def check_config(self, cfg: Config) -> None:
        """Raises ValueError unless `cfg` has this trainer's static fields."""
        if cfg.static_part() != self.config.static_part():
            a, b = cfg.static_part(), self.config.static_part()
            diff = sorted(k for k in a if a[k] != b[k])
            raise ValueError(f"config differs from the trainer's in static field(s) {diff}: "
                             "build a trainer for it with make_train")


def make_train(config: Config) -> Trainer:
    family = envs.make(config.env, max_steps=config.horizon, **config.env_kwargs_dict)
    policy = make_policy(family.obs_dim, family.action_kind, family.action_dim, config.hidden,
                         config.kernels)
    ctx = MethodContext(family=family, policy=policy)
    method = methods.make(config.method, ctx)

    def init_one(seed_id: jax.Array, cfg: Config) -> LoopState:
        k_loop, k_method = jax.random.split(seed_key(cfg.seed, seed_id))
        return LoopState(key=k_loop, task_index=jnp.int32(0), method=method.init(cfg, k_method))

    def task_metrics(metrics, mstate, env_params):
        # A divergence flag computed in the loop (no host round trip): `pblrl run` stops on it.
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(mstate)
                                    if jnp.issubdtype(x.dtype, jnp.floating)]))
        return dict(metrics, task_param=family.task_param(env_params), finite=finite)

    def task(state: LoopState, cfg: Config):
        k_task, k_step = task_keys(state.key, state.task_index)
        env_params = family.sample_params(k_task)
        mstate, metrics = method.task_step(state.method, k_step, env_params, state.task_index, cfg)
        metrics = task_metrics(metrics, mstate, env_params)
        return state.replace(task_index=state.task_index + 1, method=mstate), metrics

    block = config.parallel_tasks

    def task_block(state: LoopState, cfg: Config):
        """B tasks: their work vmapped from the block's starting state, then folded in order."""
        index = state.task_index + jnp.arange(block, dtype=jnp.int32)
        k_task, k_step = jax.vmap(task_keys, in_axes=(None, 0))(state.key, index)
        env_params = jax.vmap(family.sample_params)(k_task)
        work = jax.vmap(method.task_work, in_axes=(None, 0, 0, 0, None))(
            state.method, k_step, env_params, index, cfg)

        def fold(mstate, xs):
            w, p, i = xs
            mstate, metrics = method.task_fold(mstate, w, i, cfg)
            return mstate, task_metrics(metrics, mstate, p)

        mstate, metrics = jax.lax.scan(fold, state.method, (work, env_params, index))
        return state.replace(task_index=state.task_index + block, method=mstate), metrics

    def run_one(state: LoopState, cfg: Config, n_tasks: int):
        if block == 1:
            return jax.lax.scan(lambda s, _: task(s, cfg), state, None, length=n_tasks)
        if n_tasks % block:
            raise ValueError(f"a chunk of {n_tasks} tasks is not a multiple of "
                             f"parallel_tasks={block}")
        state, metrics = jax.lax.scan(lambda s, _: task_block(s, cfg), state, None,
                                      length=n_tasks // block)
        return state, jax.tree.map(lambda x: x.reshape((n_tasks,) + x.shape[2:]), metrics)

    per_seed = jax.vmap(run_one, in_axes=(0, None, None))
    run_chunk = jax.jit(per_seed, static_argnums=2)
    run_chunk_grid = jax.jit(jax.vmap(per_seed, in_axes=(0, 0, None)), static_argnums=2)
    # The init runs once per run: LLVM at level 1 compiles it in ~0.4x the time of the default
    # level 3 and gives the same bits on every family and method tried (key arithmetic and
    # elementwise draws; scripts/refactor_digests.py, tests/core/test_loop.py). The chunk
    # program keeps level 3: level 1 changes its bits (docs/RESULTS.md, "Compile").
    # (A jit with compiler options cannot be nested: traced inside another transformation,
    # `jax.eval_shape(trainer.init, ...)` say, init is the plain jit.)
    batched_init = jax.vmap(init_one, in_axes=(0, None))
    jit_init = jax.jit(batched_init, compiler_options=INIT_COMPILER_OPTIONS)
    nested_init = jax.jit(batched_init)

    def init(seed_ids) -> LoopState:
        ids = jnp.asarray(seed_ids)
        return (nested_init if isinstance(ids, jax.core.Tracer) else jit_init)(ids,
                                                                               traced(config))

    return Trainer(config=config, family=family, context=ctx, init=init, run_chunk=run_chunk,
                   run_chunk_grid=run_chunk_grid, task=task)


def _shape(x) -> str:
    return f"{jnp.dtype(x.dtype).name}{list(x.shape)}"


def user_frame(tb) -> str:
    """"FILE:LINE" of the innermost frame of traceback `tb` in the user's code: outside the
    libraries (jax, flax, optax, numpy, Python's own) and outside this package and envs/;
    failing that, the innermost outside the libraries (a built-in method or family); "" if
    none."""
    import os
    import sysconfig
    import traceback

    import flax
    import numpy as np
    import optax

    def root(module) -> str:
        return os.path.dirname(os.path.abspath(module.__file__)) + os.sep

    libraries = tuple(root(m) for m in (jax, flax, optax, np)) + tuple(
        os.path.abspath(sysconfig.get_paths()[k]) + os.sep for k in ("stdlib", "platstdlib"))
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep  # pblrl_jax/
    ours = (root(envs), package)
    frames = [f for f in traceback.extract_tb(tb)
              if not os.path.abspath(f.filename).startswith(libraries)
              and not f.filename.startswith("<")]
    mine = [f for f in frames if not os.path.abspath(f.filename).startswith(ours)]
    pick = (mine or frames or [None])[-1]
    return f"{pick.filename}:{pick.lineno}" if pick is not None else ""


def check_step(trainer: Trainer) -> None:
    """Raises ValueError, in one line naming the field, the expected and the actual shape, when
    one task step of the trainer's method returns a state unlike the one its init gives (the
    loop's scan needs the same pytree, shapes and dtypes), or metrics unlike their declared
    shapes (`metrics.STEP_METRICS`), or lacks a required metric. Traced with `jax.eval_shape`:
    nothing is allocated or run."""
    from pblrl_jax.core import metrics as metrics_mod

    cfg = traced(trainer.config)
    what = "init"
    try:
        state = jax.eval_shape(
            lambda c: jax.tree.map(lambda x: x[0], trainer.init(jnp.arange(1))), 0)
        what = "task_step"
        after, metrics = jax.eval_shape(trainer.task, state, cfg)
    except Exception as e:  # the user's code does not trace: its own first line says why
        first = (str(e).strip().splitlines() or [""])[0]
        where = user_frame(e.__traceback__)
        raise ValueError(f"{what} cannot be traced: {type(e).__name__}: {first}"
                         + (f" (at {where})" if where else "")) from None
    want = dict(jax.tree_util.tree_flatten_with_path(state.method)[0])
    got = dict(jax.tree_util.tree_flatten_with_path(after.method)[0])
    names = lambda d: sorted(jax.tree_util.keystr(p) for p in d)  # noqa: E731
    if jax.tree.structure(state.method) != jax.tree.structure(after.method):
        raise ValueError(f"task_step returns a state of another structure than init's: leaves "
                         f"{names(got)[:4]}, expected {names(want)[:4]}")
    for path, x in want.items():
        y = got[path]
        if (x.shape, x.dtype) != (y.shape, y.dtype):
            raise ValueError(f"task_step returns state field state{jax.tree_util.keystr(path)} "
                             f"of shape {_shape(y)}, expected {_shape(x)} (as init gives it)")
    for key in metrics_mod.STEP_REQUIRED:
        if key not in metrics:
            raise ValueError(f"task_step returns no metric {key!r} (required: "
                             f"{list(metrics_mod.STEP_REQUIRED)} and one of "
                             f"{list(metrics_mod.STEP_RETURNS)})")
    if not any(k in metrics for k in metrics_mod.STEP_RETURNS):
        raise ValueError(f"task_step returns neither of {list(metrics_mod.STEP_RETURNS)}")
    for key, (kind, rank) in metrics_mod.STEP_METRICS.items():
        if key not in metrics:
            continue
        x = metrics[key]
        if x.ndim != rank or jnp.dtype(x.dtype).kind not in {"f": "f", "i": "iu", "b": "b"}[kind]:
            want_s = {"f": "float32", "i": "int32", "b": "bool"}[kind] + (
                "[E]" if rank else "[]")
            raise ValueError(f"task_step returns metric {key!r} of shape {_shape(x)}, "
                             f"expected {want_s} (one task of one seed; metrics.STEP_METRICS)")
