"""The scalar distribution a config declares for one task parameter, checked, bounded and drawn.

    {normal: [mean, std]}   {uniform: [low, high]}   {choice: [v1, v2, ...]}  (equal odds)

each with optional `min` / `max` that clip the draw. gymnax families (`envs/gymnax_family.py`,
one per `EnvParams` field) and locomotion tasks (`envs/locomotion_task.py`, the velocity or
direction) read the same spec, so its check, its bounds and its draw live here once.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from envs.family import invalid, is_number

KINDS = ("normal", "uniform", "choice")
CLIPS = ("min", "max")


def check(family: str, where: str, d: Any, example: str) -> dict:
    """`d` checked and normalised ({kind: [floats], min?: float, max?: float}); a ValueError
    naming `family`, the key `where`, the value and what is allowed otherwise. `example` is
    what the message shows for a value that is not a mapping."""
    if not isinstance(d, dict):
        invalid(family, where, d, example)
    kinds = [k for k in d if k in KINDS]
    extra = sorted(set(d) - set(KINDS) - set(CLIPS))
    if len(kinds) != 1 or extra:
        invalid(family, where, d, f"exactly one of {list(KINDS)}, plus optional {list(CLIPS)}")
    kind, args = kinds[0], d[kinds[0]]
    if not isinstance(args, (list, tuple)) or not args or not all(map(is_number, args)):
        invalid(family, f"{where}.{kind}", args, "a list of finite numbers")
    if kind in ("normal", "uniform") and len(args) != 2:
        invalid(family, f"{where}.{kind}", args,
                "[mean, std]" if kind == "normal" else "[low, high]")
    if kind == "normal" and args[1] < 0:
        invalid(family, f"{where}.normal", args, "a std >= 0")
    if kind == "uniform" and args[1] < args[0]:
        invalid(family, f"{where}.uniform", args, "low <= high")
    out = {kind: [float(a) for a in args]}
    for c in CLIPS:
        if c in d:
            if not is_number(d[c]):
                invalid(family, f"{where}.{c}", d[c], "a finite number")
            out[c] = float(d[c])
    if "min" in out and "max" in out and out["max"] < out["min"]:
        invalid(family, f"{where}.max", out["max"], f"a number >= min={out['min']}")
    return out


def support(d: dict) -> tuple[float, float]:
    """(lo, hi): the smallest and largest value a checked `d` draws, its clips applied;
    -inf / inf where a normal draw is not clipped on that side."""
    lo, hi = -math.inf, math.inf
    if "uniform" in d:
        lo, hi = d["uniform"]
    elif "choice" in d:
        lo, hi = min(d["choice"]), max(d["choice"])
    return max(lo, d.get("min", -math.inf)), min(hi, d.get("max", math.inf))


def draw(key: jax.Array, d: dict) -> jax.Array:
    """f32[]: one draw from a checked `d`, clipped into its `min` / `max`."""
    if "normal" in d:
        m, s = d["normal"]
        v = m + s * jax.random.normal(key, ())
    elif "uniform" in d:
        v = jax.random.uniform(key, (), minval=d["uniform"][0], maxval=d["uniform"][1])
    else:
        v = jax.random.choice(key, jnp.asarray(d["choice"], jnp.float32))
    return jnp.clip(v, d.get("min", -jnp.inf), d.get("max", jnp.inf)).astype(jnp.float32)
