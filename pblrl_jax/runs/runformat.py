"""The run format: what a run directory stores of a run, how it is written, and what
identifies it across versions. The one home of `RunSpec`, its config.yaml mapping, its identity
(the hash a resume must match), the legacy meaning of stored files, the seed-range form, the
YAML dump and the atomic writes every run file goes through (`write_text`, `replacing`).

A run directory's config.yaml and its identity hold a `Config` flat, in the shape of the first
release: one mapping of keys, a method's options among them (`maml_order: 2`). Options added
later are left out while they hold the value that reproduces a run made before them, so those
runs keep their identity and resume:

- `OPTIONAL`: run-wide fields added later, left out at their default;
- `LEGACY`: fields whose default changed, left out at the old value (what a stored file lacking
  them means, `stored_mapping`); `RUN_LEGACY` the same for run settings;
- a method's options are left out at their default, except `FIRST_RELEASE`'s, which every
  stored config holds, whatever its method (the first release's flat Config had them).

Reading an experiment file (a stored one included) into RunSpecs is `yaml_config`'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
from typing import Any, Optional

import yaml

from pblrl_jax.core.checks import is_int
from pblrl_jax.core.config import Config

# Run-wide fields added after the first release, with their defaults.
OPTIONAL = {"parallel_tasks": 1}
# Fields whose default changed after runs were made: the value a stored config means when it
# lacks the key.
LEGACY = {"kernels": "reference"}
# The options the first release's flat Config held for every method (MAML's), at its defaults.
FIRST_RELEASE = {"maml_order": 2, "maml_lr": 0.1}
# A run's settings besides its Config, with their defaults in an experiment file.
RUN_DEFAULTS = {"seeds": 10, "tasks": 2000, "chunk": None, "checkpoint_every": None, "keep": 3,
                "seed_groups": "auto", "on_diverge": "stop", "seed_ids": None}
ON_DIVERGE = ("stop", "continue")
# Run keys whose default changed after runs were made: what a stored file lacking them means.
RUN_LEGACY = {"seed_groups": 1}
# Keys that change results: a resume refuses a config.yaml whose values differ from the
# checkpoint's here. tasks / chunk / checkpoint_every / keep / on_diverge / description may
# change.
IDENTITY_RUN_KEYS = ("seeds",)


def config_mapping(config: Config) -> dict:
    """`config` as a stored config.yaml and the identity hold it: `Config.to_dict` without
    the later options at the values of a run made before them, with `FIRST_RELEASE`'s keys."""
    d = config.to_dict()
    defaults = config.options.defaults()
    own = {k: d.pop(k) for k in defaults}
    out = {k: v for k, v in d.items()
           if not (k in OPTIONAL and v == OPTIONAL[k]) and not (k in LEGACY and v == LEGACY[k])}
    out.update({k: own.get(k, v) for k, v in FIRST_RELEASE.items()})
    out.update({k: v for k, v in own.items() if k not in FIRST_RELEASE and v != defaults[k]})
    return out


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run: a `Config` plus how many seeds and tasks, and how to chunk/checkpoint it."""

    config: Config
    seeds: int
    tasks: int
    chunk: int
    checkpoint_every: int
    keep: int
    seed_groups: int = 1  # or "auto" until the run starts (`resolved`)
    on_diverge: str = "stop"  # ON_DIVERGE; how the runner treats a diverged seed, not results
    seed_start: int = 0  # seed ids seed_start .. seed_start + seeds - 1 (`seed_ids: A:B`)
    name: str = ""  # sub-path inside the experiment's directory ("" for a single run)
    description: str = ""
    plugins: tuple = ()  # resolved plugin modules / absolute .py paths (imported already)
    logger: tuple = ()  # tracking.LOGGERS names; how a run is watched, not what it computes

    def resolved(self) -> "RunSpec":
        """This run with its seed groups resolved on this machine (`seed_groups.resolve`: auto
        becomes a number); a number stays as it is."""
        from pblrl_jax.runs import seed_groups

        return dataclasses.replace(self, seed_groups=seed_groups.resolve(self.seed_groups,
                                                                          self.seeds))

    @property
    def seed_range(self) -> tuple[int, int]:
        """(A, B): this run holds seeds A..B-1."""
        return self.seed_start, self.seed_start + self.seeds

    @property
    def seed_ids(self):
        """i32[S]: the seed ids A..B-1 (`loop.seed_key` gives each its stream)."""
        import numpy as np

        return np.arange(self.seed_start, self.seed_start + self.seeds, dtype=np.int32)

    def to_dict(self) -> dict:
        """The resolved, flat mapping written to a run's config.yaml."""
        d = {"description": self.description} if self.description else {}
        if self.plugins:
            d["plugins"] = list(self.plugins)
        if self.logger:
            d["logger"] = list(self.logger)
        d.update(config_mapping(self.config))
        d.update(seeds=self.seeds, tasks=self.tasks, chunk=self.chunk,
                 checkpoint_every=self.checkpoint_every, keep=self.keep)
        if self.seed_groups != 1:
            d["seed_groups"] = self.seed_groups
        if self.on_diverge != "stop":  # written only when used: older files stay as they were
            d["on_diverge"] = self.on_diverge
        if self.seed_start:
            d["seed_ids"] = format_seed_range(*self.seed_range)
        return d

    def identity(self) -> dict:
        """What determines the results (Config + seeds): a resume must match it exactly. A
        method's options that change only what a run keeps (`KEPT_OUT_OF_IDENTITY`, e.g.
        PB-LRL's `prior_history`) are left out."""
        d = config_mapping(self.config)
        for k in type(self.config.options).KEPT_OUT_OF_IDENTITY:
            d.pop(k, None)
        d.update({k: getattr(self, k) for k in IDENTITY_RUN_KEYS})
        # Seed groups change results at the level of float rounding: part of the identity, but
        # only when used, so runs made before the option keep theirs.
        if self.seed_groups != 1:
            d["seed_groups"] = self.seed_groups
        # A seed range from 0 is the run of that many seeds (same ids, same streams).
        if self.seed_start:
            d["seed_ids"] = format_seed_range(*self.seed_range)
        return d

    def identity_hash(self) -> str:
        return identity_hash(self.identity())


def format_seed_range(a: int, b: int) -> str:
    """"A:B", the form `seed_ids` is written in."""
    return f"{a}:{b}"


def seed_range_value(v: Any) -> Optional[tuple[int, int]]:
    """A `seed_ids` value ("A:B", or [A, B]) as (A, B) with integers 0 <= A < B; None where it
    is not one."""
    if isinstance(v, str):
        parts = v.strip().split(":")
        if len(parts) != 2 or not all(re.fullmatch(r"\s*\d+\s*", p) for p in parts):
            return None
        v = [int(p) for p in parts]
    if (isinstance(v, (list, tuple)) and len(v) == 2 and all(is_int(x) for x in v)
            and 0 <= v[0] < v[1]):
        return int(v[0]), int(v[1])
    return None


def identity_hash(identity: dict) -> str:
    blob = json.dumps(identity, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def stored_mapping(d: dict) -> dict:
    """A mapping a run wrote (config.yaml, experiment.yaml) with the legacy meaning of the keys it
    lacks (`LEGACY`, `RUN_LEGACY`): what it meant when it was written."""
    return {**LEGACY, **RUN_LEGACY, **d}


def for_storage(d: dict) -> dict:
    """The inverse of `stored_mapping` for a user's experiment mapping about to be stored: the
    keys whose default changed are written out at today's default, so that the stored file keeps
    meaning what it means now."""
    today = {k: getattr(Config(), k) for k in LEGACY}
    today.update({k: RUN_DEFAULTS[k] for k in RUN_LEGACY})
    return {**today, **d}


def _implied(k: str):
    """What an identity lacking key `k` means: identities leave out the options added later
    while they hold the value of a run made before them (`config_mapping`, `RunSpec.identity`),
    so a message shows that value, not a placeholder."""
    from pblrl_jax.core import methods

    implied = {k: v for m in methods.REGISTRY.values() for k, v in m.options.defaults().items()}
    implied.update({**OPTIONAL, **LEGACY, **RUN_LEGACY})
    return implied.get(k, "<absent>")


def diff_identity(a: dict, b: dict) -> list:
    """Keys whose values differ between two identity dicts: [(key, a_value, b_value)], a key
    one of them lacks shown at the value its absence means."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, _implied(k)), b.get(k, _implied(k))
        if json.dumps(va, sort_keys=True, default=str) != json.dumps(vb, sort_keys=True,
                                                                     default=str):
            out.append((k, va, vb))
    return out


# Atomic writes: every file of a run directory is written to a temporary and moved over.


def discard(tmp: str) -> None:
    """Removes a temporary file a failed write left (on a full disk it holds the space the
    error message's own progress.json update needs)."""
    try:
        os.remove(tmp)
    except OSError:
        pass


def named_error(e: OSError, path: str) -> OSError:
    """`e` with the file it was writing (a failed write() names none): a full disk's message
    says which file."""
    if e.filename is None:
        e.filename = path
    return e


@contextlib.contextmanager
def replacing(path: str, tmp: str):
    """Yields `tmp` to be written, then moves it over `path` (atomic); on any failure the
    temporary is removed, and an OSError names `path` (the file the user asked for)."""
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        discard(tmp)
        raise named_error(e, path)
    except BaseException:
        discard(tmp)
        raise


def write_text(path: str, text: str) -> None:
    """`path` replaced atomically by `text`."""
    with replacing(path, f"{path}.tmp{os.getpid()}") as tmp, open(tmp, "w") as f:
        f.write(text)


def dump_yaml(data: dict, path: str, header: str = "") -> None:
    """Writes `data` as YAML atomically (`write_text`), `header` as # comment lines first."""
    text = "".join(f"# {line}\n" for line in header.splitlines()) if header else ""
    write_text(path, text + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
