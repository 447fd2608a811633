"""Checkpoints of the whole `LoopState` with orbax-checkpoint.

A checkpoint is an orbax step directory `checkpoints/<tasks_done>/` with two items:
  - `state`: the flattened `LoopState` leaves as {"leaf_00000": array, ...} (the PRNG key is
    already raw uint32 key data, so nothing needs orbax's typed-key support);
  - `meta`: JSON with the tasks done, the resolved config and its identity hash, the leaf
    shapes/dtypes/paths, a SHA-256 of the leaves' bytes (checked on restore, so a corrupted
    checkpoint is an error, never garbage) and the SHA-256 of every metrics file written so far.

orbax writes each step to a temporary directory and renames it when complete, so a process
killed mid-save leaves the previous checkpoint intact. Saves are asynchronous; `wait()` blocks
until they are on disk. `Checkpointer.restore(target)` needs a target `LoopState` of the right
structure, e.g. `trainer.init(jnp.arange(S))`.
"""

from __future__ import annotations

import hashlib
import logging
import os
from typing import Any, Optional

import jax
import numpy as np

from pblrl_jax.errors import CheckpointError

FORMAT_VERSION = 1


def _quiet_orbax() -> None:
    for name in ("absl", "orbax", "orbax.checkpoint"):
        logging.getLogger(name).setLevel(logging.ERROR)


class _NoOrbaxErrors(logging.Filter):
    """Drops the ERROR records orbax's background threads log with a traceback when a save
    fails: the same failure reaches the runner as an exception, which reports it in one
    line."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno >= logging.ERROR and f"{os.sep}orbax{os.sep}"
                    in (record.pathname or ""))


def _ocp():
    import orbax.checkpoint as ocp

    _quiet_orbax()
    absl = logging.getLogger("absl")
    if not any(isinstance(f, _NoOrbaxErrors) for f in absl.filters):
        absl.addFilter(_NoOrbaxErrors())
    mute_closed_loop_noise()
    return ocp


def flatten_state(state: Any) -> tuple[dict, dict]:
    """(leaves as {"leaf_00000": np.ndarray}, structure description for the meta item)."""
    path_leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    leaves = {}
    structure = {"paths": [], "shapes": [], "dtypes": []}
    for i, (path, leaf) in enumerate(path_leaves):
        arr = np.asarray(jax.device_get(leaf))
        leaves[f"leaf_{i:05d}"] = arr
        structure["paths"].append(jax.tree_util.keystr(path))
        structure["shapes"].append(list(arr.shape))
        structure["dtypes"].append(str(arr.dtype))
    return leaves, structure


def leaves_digest(leaves: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(leaves):
        arr = np.ascontiguousarray(leaves[k])
        h.update(k.encode())
        h.update(str(arr.dtype).encode())
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


class Checkpointer:
    """Saves and restores `LoopState`s under `directory`, keeping the last `keep` steps."""

    def __init__(self, directory: str, keep: int = 3, create: bool = True):
        ocp = _ocp()
        self.directory = os.path.abspath(directory)
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        extra = {}
        if jax.process_count() > 1:  # process 0 alone writes and reads (the state is whole there)
            extra["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=0, active_processes={0})
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=create, enable_async_checkpointing=True, **extra,
        )
        self._ocp = ocp
        self._closed = False
        self._mngr = ocp.CheckpointManager(self.directory, options=options,
                                           item_names=("state", "meta"))

    def steps(self) -> list[int]:
        """Completed checkpoints (tasks done), oldest first."""
        self._mngr.reload()
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> Optional[int]:
        s = self.steps()
        return s[-1] if s else None

    def save(self, tasks_done: int, state: Any, meta: dict) -> None:
        """Starts an asynchronous save of `state` at step `tasks_done` (see `wait`)."""
        leaves, structure = flatten_state(state)
        meta = dict(meta, format_version=FORMAT_VERSION, tasks_done=int(tasks_done),
                    structure=structure, leaves_sha256=leaves_digest(leaves))
        ocp = self._ocp
        self._mngr.save(int(tasks_done), args=ocp.args.Composite(
            state=ocp.args.StandardSave(leaves), meta=ocp.args.JsonSave(meta)), force=True)

    def delete(self, steps: list[int]) -> None:
        """Deletes the checkpoints at `steps` (e.g. those past a `resume --step K`)."""
        self._mngr.wait_until_finished()
        for step in steps:
            self._mngr.delete(int(step))
        self._mngr.reload()

    def wait(self) -> None:
        """Blocks until every started save is complete on disk."""
        self._mngr.wait_until_finished()

    def read_meta(self, step: int) -> dict:
        ocp = self._ocp
        try:
            out = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = out.meta
        except Exception as e:  # orbax raises many kinds
            mute_closed_loop_noise()
            self.close(quiet=True)
            raise CheckpointError(
                f"checkpoint {self._where(step)} is unreadable (meta): {short_error(e)}") from None
        if not isinstance(meta, dict) or "tasks_done" not in meta:
            raise CheckpointError(f"checkpoint {self._where(step)} has no valid meta item")
        return meta

    def restore(self, target: Any, step: Optional[int] = None) -> tuple[Any, dict]:
        """Restores into the structure of `target`; returns (state, meta).

        Raises CheckpointError if there is no checkpoint, if the checkpoint's structure differs
        from `target`'s, or if its bytes do not match the digest recorded at save time.
        """
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; "
                                  f"available: {steps}")
        meta = self.read_meta(step)
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"checkpoint {self._where(step)} has format version "
                                  f"{meta.get('format_version')}, expected {FORMAT_VERSION}")
        leaves_t, struct_t = flatten_state(target)
        struct_c = meta.get("structure", {})
        legacy = struct_c != struct_t and _without_optional(struct_t) == struct_c
        if struct_c != struct_t and not legacy:
            diffs = [f"{p}: {s}/{d}" for p, s, d in zip(
                struct_c.get("paths", []), struct_c.get("shapes", []), struct_c.get("dtypes", []))
                if [p, s, d] not in [list(x) for x in zip(struct_t["paths"], struct_t["shapes"],
                                                          struct_t["dtypes"])]]
            raise CheckpointError(
                f"checkpoint {self._where(step)} does not match this run's state structure "
                f"({len(struct_c.get('paths', []))} vs {len(struct_t['paths'])} leaves; "
                f"first differences: {diffs[:3]}); was it written by another config or code "
                f"version?")
        ocp = self._ocp
        if legacy:  # the checkpoint's own leaves; the optional ones are filled in below
            abstract = {f"leaf_{i:05d}": jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype))
                        for i, (shape, dtype) in enumerate(zip(struct_c["shapes"],
                                                               struct_c["dtypes"]))}
        else:
            abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in leaves_t.items()}
        try:
            out = self._mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))
            leaves = {k: np.asarray(v) for k, v in out.state.items()}
        except Exception as e:
            mute_closed_loop_noise()
            self.close(quiet=True)
            raise CheckpointError(
                f"checkpoint {self._where(step)} is corrupted or incomplete: {short_error(e)}"
                + self._others(step, steps)) from None
        if set(leaves) != set(abstract) or leaves_digest(leaves) != meta.get("leaves_sha256"):
            raise CheckpointError(
                f"checkpoint {self._where(step)} is corrupted: its arrays do not match the "
                f"SHA-256 recorded when it was saved" + self._others(step, steps))
        if legacy:
            leaves = _fill_optional(struct_c, struct_t, leaves, leaves_t)
        treedef = jax.tree_util.tree_structure(target)
        state = jax.tree_util.tree_unflatten(
            treedef, [jax.numpy.asarray(leaves[k]) for k in sorted(leaves)])
        return state, meta

    def close(self, quiet: bool = False) -> None:
        """Waits for pending saves and releases orbax's threads (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mngr.wait_until_finished()
            self._mngr.close()
        except Exception:
            if not quiet:
                raise

    def _where(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def _others(self, step: int, steps: list) -> str:
        older = [s for s in steps if s < step]
        if not older:
            return ""
        return (f"; older checkpoints exist at tasks {older}: `pblrl resume "
                f"{os.path.dirname(os.path.dirname(self.directory + os.sep))} --step {older[-1]}` continues from one (metrics past it are dropped)")


# orbax writes a step into NAME.orbax-checkpoint-tmp... and renames it when complete.
_TMP_MARK = ".orbax-checkpoint-tmp"


def committed_steps(directory: str) -> list[int]:
    """The checkpoints complete on disk (tasks done, oldest first), read from the directory
    itself, never from a manager's memory: an asynchronous save that was started may still
    fail (a full disk), so only a step directory orbax renamed into place, holding both
    items' metadata, counts."""
    if not os.path.isdir(directory):
        return []
    return sorted(int(n) for n in os.listdir(directory) if n.isdigit() and all(
        os.path.isfile(os.path.join(directory, n, *f))
        for f in (("meta", "metadata"), ("state", "_METADATA"))))


def remove_partial(directory: str) -> None:
    """Removes the temporary directories of saves that never completed (a full disk, a
    kill): orbax's own half-written files, never a checkpoint."""
    import shutil

    if os.path.isdir(directory):
        for n in os.listdir(directory):
            if _TMP_MARK in n:
                shutil.rmtree(os.path.join(directory, n), ignore_errors=True)


def _optional_filler(path: str):
    """The filler of a state leaf added after checkpoints were first written (None: the leaf
    is required). PB-LRL's prior history (`methods.pblrl.PriorHistory`) restores as an empty
    ring: nothing is known of the priors before the checkpoint, so span certificates of such a
    run reach back only to the first window start after it was resumed."""
    from pblrl_jax.methods import pblrl

    return pblrl.empty_history_leaf if path.startswith(".method.history.") else None


def _without_optional(structure: dict) -> dict:
    keep = [i for i, p in enumerate(structure["paths"]) if _optional_filler(p) is None]
    return {k: [structure[k][i] for i in keep] for k in ("paths", "shapes", "dtypes")}


def _fill_optional(struct_c: dict, struct_t: dict, leaves_c: dict, leaves_t: dict) -> dict:
    """The target's leaves (named by its own order) from a checkpoint that lacks the optional
    ones: each required leaf from the checkpoint by its path, each optional one filled."""
    by_path = {p: leaves_c[f"leaf_{i:05d}"] for i, p in enumerate(struct_c["paths"])}
    out = {}
    for i, p in enumerate(struct_t["paths"]):
        name = f"leaf_{i:05d}"
        fill = _optional_filler(p)
        out[name] = by_path[p] if fill is None else fill(p, leaves_t[name])
    return out


def mute_closed_loop_noise() -> None:
    """After a failed orbax restore, tensorstore's pending callbacks hit orbax's closed asyncio
    loop and print "RuntimeError: Event loop is closed" tracebacks as unraisable exceptions;
    drop those (only those), so the user sees the one-line error instead."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "_pblrl_filter", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc):
            return
        previous(unraisable)

    hook._pblrl_filter = True
    sys.unraisablehook = hook


def short_error(e: BaseException, limit: int = 300) -> str:
    msg = f"{type(e).__name__}: {e}"
    msg = " ".join(msg.split())
    return msg if len(msg) <= limit else msg[:limit] + "..."
