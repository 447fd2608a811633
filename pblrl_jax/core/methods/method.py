"""What a lifelong method is: its own config pytree (`MethodConfig`) and its definition
(`Method`: the config's class, capability flags, init and task_step).

A method's config holds the hyper-parameters only it reads (MAML's inner step size and order,
PB-LRL's Section-6 options, a plug-in's own step size), in the manner of rejax's algorithms: a
`flax.struct` dataclass whose `struct.field(pytree_node=False)` fields are static (they shape the
compiled program) and whose other fields are traced leaves (sweepable in one call, tracers
inside the loop). It rides inside the run's `Config` as `Config.options`, so a method reads
`cfg.options.<field>` and the run-wide fields as `cfg.<field>`.

Users and stored files name the options flat, as they always did (`maml_order: 2`,
`--set meta_steps=3`): a field's flat key is `FLAT_PREFIX + field name` (MAML's `order` is
`maml_order`); `from_flat` / `to_flat` map between the two shapes.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, ClassVar, Optional

from flax import struct


def static(default):
    """A static (compile-time) field of a method's config."""
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class MethodConfig:
    """A method's own config (a pytree; no fields here: a method without options has none).

    Subclasses add fields, set `FLAT_PREFIX`, and override `validate` (checks and resolves
    against the run's `Config`, with `checks.fail`) and, where a flat value is not the field's
    value itself, `from_flat` / `to_flat`.
    """

    FLAT_PREFIX: ClassVar[str] = ""  # a field's flat key is FLAT_PREFIX + its name
    # Flat keys of options that change what a run keeps, never what it computes: left out of a
    # run's identity (runformat.RunSpec.identity), so a resume may change them.
    KEPT_OUT_OF_IDENTITY: ClassVar[tuple] = ()

    @classmethod
    def flat_keys(cls) -> dict:
        """{flat key: field name}, in field order."""
        return {cls.FLAT_PREFIX + f.name: f.name for f in dataclasses.fields(cls)}

    @classmethod
    def traced_keys(cls) -> tuple:
        """The flat keys of the traced (pytree leaf) fields."""
        return tuple(cls.FLAT_PREFIX + f.name for f in dataclasses.fields(cls)
                     if f.metadata.get("pytree_node", True))

    @classmethod
    def defaults(cls) -> dict:
        """{flat key: default value} (as `to_flat` writes it)."""
        return cls().to_flat()

    @classmethod
    def from_flat(cls, flat: dict) -> "MethodConfig":
        """The config from flat keys (each a key of `flat_keys`); missing ones default."""
        names = cls.flat_keys()
        return cls(**{names[k]: v for k, v in flat.items()})

    def to_flat(self) -> dict:
        """{flat key: plain value}: what a run's config.yaml and identity hold."""
        return {k: getattr(self, name) for k, name in self.flat_keys().items()}

    def validate(self, run) -> "MethodConfig":
        """Checks the options against the run's `Config` `run` (its run-wide fields as Python
        values); returns them resolved (defaults filled in). Raises ValueError (`checks.fail`)."""
        return self

    def block_multiples(self, run) -> dict:
        """{key: window length}: the window lengths that `parallel_tasks` must divide (a window
        is a whole number of blocks), asked of a method with `uses_window`: N by default."""
        return {"N": run.N}


@dataclasses.dataclass(frozen=True, eq=False)
class Method:
    """One lifelong method: its config class, what it can do, and its two (or four) functions.

    `init(ctx, cfg, key) -> state`; `task_step(ctx, state, key, env_params, task_index, cfg)
    -> (state, metrics)`, with `cfg` the run's `Config` pytree. The optional split
    `task_work(ctx, state, key, env_params, task_index, cfg) -> work` (reading only state fixed
    within a window) and `task_fold(ctx, state, work, task_index, cfg) -> (state, metrics)`,
    with task_step = fold(work(...)), lets `parallel_tasks: B` vmap a block's work.
    """

    name: str
    init: Callable
    task_step: Callable
    options: type = MethodConfig  # its config class (`Config.options` is one)
    task_work: Optional[Callable] = None
    task_fold: Optional[Callable] = None
    # Capability flags (what the shell asks instead of comparing names):
    has_bound: bool = False  # reports a PAC-Bayes bound per window: `pblrl certify` applies
    uses_window: bool = False  # a meta update every N tasks: labels name N, N is checked

    @property
    def parallel(self) -> bool:
        """Whether it has the (task_work, task_fold) split that `parallel_tasks > 1` needs."""
        return self.task_work is not None
