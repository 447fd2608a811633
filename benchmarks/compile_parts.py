"""Where a cold start's compile time goes: the run's chunk program traced, lowered and compiled
by XLA, each timed apart, with the program's size at each stage.

Builds the trainer of an experiment YAML as `pblrl run` does (the same overrides), and for one
seed group's chunk program (`Trainer.run_chunk` at the run's chunk length) times:
  trace     Python tracing to a jaxpr (`jit(...).trace`),
  lower     jaxpr to StableHLO (`.lower()`),
  compile   XLA's HLO passes and code generation (`.compile()`), no persistent cache,
and the init program likewise. Prints one JSON line:

    python benchmarks/compile_parts.py experiments/default.yaml --seeds 10 --tasks 2000 \
        --set N=50 --chunk 200          # the paper protocol as `pblrl run` compiles it
    python benchmarks/compile_parts.py experiments/fig4.yaml --set method=pblrl

`--parts` also compiles, each alone at the loop's shapes (the seed group vmapped, abstract
inputs, nothing run), the pieces one task step is made of, and reports each one's
`<part>_lower_s` (trace + lower) and `<part>_compile_s`: `sample` (the task's keys and env
params), `task_work` (a window-parallel method's work: PB-LRL's theta ~ P, cost rollout and
gradient, and fine-tuning) with two of its pieces, `cost` (the cost rollout of
`cost_episodes` episodes, its costs and `vpg.surrogate_grad`) and `finetune` (`vpg.finetune`
of `finetune_episodes`), `task_fold` (the window sum, the meta step and its bounds), and
`task_step` (one whole task, what the scan body holds). The parts overlap (task_step holds
the others), so their sum exceeds `compile_s`; their ratio says where it goes.

`--opt-level L` compiles the same lowered program a second time at LLVM optimisation level L
(XLA's `xla_backend_optimization_level`; its default is 3), runs both compiled programs once
from the initial state and reports whether every output is bit-identical, so a user sees what a
cheaper code generation saves and whether it changes results for their config. `--xla-flags`
adds XLA flags for this process (results under them are not checked).

XLA's own split of `compile` (HLO passes against LLVM code generation) is in its log:
`TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=cpu_compiler=1 python benchmarks/compile_parts.py ...`
prints "Running HLO passes on [jit_run_one] ... time" and "Compiling [jit_run_one] ... time".
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="experiment YAML")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--tasks", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=None)
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    ap.add_argument("--opt-level", type=int, default=None, choices=range(4),
                    help="also compile at this xla_backend_optimization_level and compare")
    ap.add_argument("--xla-flags", default="", help="extra XLA_FLAGS for this process")
    ap.add_argument("--parts", action="store_true",
                    help="also compile the pieces of one task step alone")
    a = ap.parse_args()
    if a.xla_flags:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + a.xla_flags).strip()

    import jax
    import jax.numpy as jnp

    from pblrl_jax.runs import devices, seed_groups
    from pblrl_jax.core.config import traced
    from pblrl_jax.core.loop import make_train
    from pblrl_jax.runs.experiment_file import load

    jax.config.update("jax_compilation_cache_dir", None)  # always a cold compile
    exp = load(a.config, a.set)
    if len(exp.runs) != 1:
        raise SystemExit(f"{a.config} has {len(exp.runs)} runs; pick one with --set method=M")
    spec = exp.runs[0]
    seeds = a.seeds or spec.seeds
    tasks = a.tasks or spec.tasks
    chunk = min(a.chunk or spec.chunk or tasks, tasks)
    groups = seed_groups.default(seeds)
    out = {"config": a.config, "overrides": a.set, "xla_flags": a.xla_flags,
           "seeds_per_group": seeds // groups, "chunk": chunk}

    t0 = time.perf_counter()
    trainer = make_train(spec.config)
    out["make_train_s"] = time.perf_counter() - t0
    cfg = traced(spec.config)
    ids = jnp.arange(seeds // groups)

    t0 = time.perf_counter()
    state = trainer.init(ids)  # its own jit: trace + lower + compile + run, measured whole
    jax.block_until_ready(state)
    out["init_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    traced_fn = trainer.run_chunk.trace(state, cfg, chunk)
    out["trace_s"] = time.perf_counter() - t0
    out["jaxpr_eqns"] = _count_eqns(traced_fn.jaxpr)
    t0 = time.perf_counter()
    lowered = traced_fn.lower()
    out["lower_s"] = time.perf_counter() - t0
    text = lowered.as_text()
    out["stablehlo_ops"] = len(re.findall(r"^\s*(?:%\S+ = )?\"?[a-z_]+\.[a-z_]+", text, re.M))
    t0 = time.perf_counter()
    compiled = lowered.compile()
    out["compile_s"] = time.perf_counter() - t0
    hlo = compiled.as_text()
    out["optimized_hlo_instructions"] = sum(1 for line in hlo.splitlines()
                                            if re.match(r"^\s+(ROOT )?%?\S+ = ", line))
    out["optimized_hlo_computations"] = sum(1 for line in hlo.splitlines()
                                            if re.match(r"^(ENTRY )?%?\S+ .*\{$", line))
    out["fusions"] = hlo.count(" fusion(")
    out["while_loops"] = hlo.count(" while(")
    out["total_s"] = out["trace_s"] + out["lower_s"] + out["compile_s"]
    if a.opt_level is not None:
        t0 = time.perf_counter()
        other = lowered.compile(compiler_options={"xla_backend_optimization_level": a.opt_level})
        out[f"compile_s_opt_level_{a.opt_level}"] = time.perf_counter() - t0
        runs = {}
        for name, prog in (("default", compiled), (f"opt_level_{a.opt_level}", other)):
            t0 = time.perf_counter()
            runs[name] = jax.block_until_ready(prog(state, cfg))
            out[f"run_s_{name}"] = time.perf_counter() - t0
        out["bit_identical"] = _same(*runs.values())
    if a.parts:
        out.update(_parts(trainer, state, cfg))
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}))


def _parts(trainer, state, cfg) -> dict:
    """{part_lower_s, part_compile_s} of each piece of one task step (module doc, `--parts`),
    each jitted alone over the seed group (vmapped; `cfg` an argument, as in the loop),
    lowered from abstract inputs."""
    import jax
    import jax.numpy as jnp

    from pblrl_jax.core import costs, rollout, vpg
    from pblrl_jax.core.loop import task_keys
    from pblrl_jax.core.methods import get as get_method
    from pblrl_jax.core.methods.common import finetune

    ctx, fam, pol = trainer.context, trainer.family, trainer.context.policy
    method = get_method(trainer.config.method)
    one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    params = jax.eval_shape(fam.sample_params, key)
    theta = jax.ShapeDtypeStruct((pol.n_params,), jnp.float32)

    def sample(s, c):
        return fam.sample_params(task_keys(s.key, s.task_index)[0])

    def cost(k, th, p, c):
        traj = rollout.rollout(k, th, fam.env, p, pol, c.cost_episodes, c.horizon)
        return (jnp.mean(costs.trajectory_costs(traj, fam)),
                vpg.surrogate_grad(th, traj, costs.cost_weights(traj, fam), pol))

    parts = {"sample": (sample, (one,)),
             "cost": (cost, (key, theta, params)),
             "finetune": (lambda k, th, p, c: finetune(ctx, c, k, th, p, c.finetune_episodes),
                          (key, theta, params)),
             "task_step": (trainer.task, (one,))}
    if method.task_work is not None:
        def work(m, k, p, i, c):
            return method.task_work(ctx, m, k, p, i, c)

        abstract = (one.method, key, params, one.task_index)
        w = jax.eval_shape(work, *abstract, cfg)
        parts["task_work"] = (work, abstract)
        parts["task_fold"] = (lambda m, w_, i, c: method.task_fold(ctx, m, w_, i, c),
                              (one.method, w, one.task_index))
    width = jax.tree.leaves(state)[0].shape[0]
    out = {}
    for name, (fn, args) in parts.items():
        batched = jax.tree.map(lambda x: jax.ShapeDtypeStruct((width,) + x.shape, x.dtype), args)
        prog = jax.jit(jax.vmap(fn, in_axes=(0,) * len(args) + (None,)))
        t0 = time.perf_counter()
        lowered = prog.lower(*batched, cfg)
        out[f"{name}_lower_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        lowered.compile()
        out[f"{name}_compile_s"] = time.perf_counter() - t0
    return out


def _same(a, b) -> bool:
    """Every leaf equal bit for bit (NaN equal to NaN; PRNG keys by their data)."""
    import jax
    import numpy as np

    def host(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return all(np.array_equal(host(x), host(y), equal_nan=True)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _count_eqns(jaxpr) -> int:
    """Equations in a closed jaxpr, sub-jaxprs (scan, while, cond bodies) included."""
    import jax

    j = jaxpr.jaxpr if hasattr(jaxpr, "jaxpr") else jaxpr
    n = 0
    for eqn in j.eqns:
        n += 1
        for sub in _subs(eqn):
            n += _count_eqns(sub)
    return n


def _subs(eqn):
    for v in eqn.params.values():
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if hasattr(x, "eqns") or hasattr(x, "jaxpr"):
                yield x


if __name__ == "__main__":
    main()
