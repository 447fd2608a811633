"""Checkpoints of the whole `LoopState` with orbax-checkpoint.

A checkpoint is an orbax step directory `checkpoints/<tasks_done>/` with two items:
  - `state`: the flattened `LoopState` leaves as {"leaf_00000": array, ...} (the PRNG key is
    already raw uint32 key data, so nothing needs orbax's typed-key support);
  - `meta`: JSON with the tasks done, the resolved config and its identity hash, the leaf
    shapes/dtypes/paths, a SHA-256 of the leaves' bytes (checked on restore, so a corrupted
    checkpoint is an error, never garbage) and the SHA-256 of every metrics file written so far.

Several processes (`Checkpointer(sharded=True)` in a `jax.distributed` run): every process
saves its own shards of the globally sharded state into the same step directory (orbax's
multi-process save: its barriers keep the processes in step, process 0, the primary host,
writes the metadata and the meta item and renames the step into place when every process has
written), and every process restores its own shards. The state item is the same orbax array
item, so one process restores such a checkpoint whole (onto one device). Its digest cannot be
taken over each leaf's bytes in one piece (no process holds them), so its meta says
`"digest": "rows"`: the SHA-256 over the SHA-256 of every row (axis 0, the seeds) of every
leaf, which each process computes for the rows it holds and gathers (32 bytes a row); the
restore checks whichever digest the meta names. Checkpoints of one process keep the
whole-bytes digest (no `digest` key), as before.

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

from pblrl_jax.runs import devices
from pblrl_jax.runs.errors import CheckpointError

FORMAT_VERSION = 1
ROWS = "rows"  # meta["digest"] of a sharded save: `rows_digest`; absent: `leaves_digest`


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


def named_leaves(state: Any) -> tuple[dict, dict]:
    """(leaves as {"leaf_00000": leaf}, untouched: jax.Arrays stay where they are, the
    structure description of `flatten_state`). No transfer: for a state that spans several
    processes, whose leaves no process can fetch whole."""
    path_leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    leaves = {f"leaf_{i:05d}": leaf for i, (_, leaf) in enumerate(path_leaves)}
    structure = {"paths": [jax.tree_util.keystr(p) for p, _ in path_leaves],
                 "shapes": [list(np.shape(x)) for _, x in path_leaves],
                 "dtypes": [str(np.dtype(x.dtype)) for _, x in path_leaves]}
    return leaves, structure


def spans_processes(state: Any) -> bool:
    """Whether some leaf of `state` lies on several processes' devices (a sharded save)."""
    return any(isinstance(x, jax.Array) and not x.is_fully_addressable
               for x in jax.tree.leaves(state))


def rows_digest(leaves: dict) -> str:
    """The `"digest": "rows"` SHA-256 of `leaves` ({name: array}, each of R_k rows along axis
    0; a scalar is one row): over each leaf in name order, its name, dtype and shape, then the
    32-byte SHA-256 of each of its rows' bytes in row order. The same on one process (whole
    arrays) as on several (arrays sharded by rows): each process hashes the rows it holds and
    the [P, L, R, 32] table of every process's hashes is gathered (a collective: every process
    calls it). Raises CheckpointError if some row is held by no process."""
    names = sorted(leaves)
    n_rows = [int(np.shape(leaves[k])[0]) if np.ndim(leaves[k]) else 1 for k in names]
    width = max(n_rows, default=0)
    table = np.zeros((len(names), width, 32), np.uint8)  # [L, R, 32]
    held = np.zeros((len(names), width), np.uint8)  # [L, R]
    for i, k in enumerate(names):
        for start, block in devices.held_rows(leaves[k]):
            for r in range(block.shape[0]):
                h = hashlib.sha256(np.ascontiguousarray(block[r]).tobytes()).digest()
                table[i, start + r] = np.frombuffer(h, np.uint8)
                held[i, start + r] = 1
    tables, helds = devices.gather_hosts(table), devices.gather_hosts(held)  # [P, ...]
    who = helds.argmax(axis=0)  # [L, R]: a process that holds the row
    table = np.take_along_axis(tables, who[None, ..., None], axis=0)[0]
    h = hashlib.sha256()
    for i, k in enumerate(names):
        if not helds[:, i, :n_rows[i]].any(axis=0).all():
            raise CheckpointError(f"{k}: some rows are held by no process")
        h.update(k.encode())
        h.update(str(np.dtype(leaves[k].dtype)).encode())
        h.update(str(tuple(np.shape(leaves[k]))).encode())
        h.update(table[i, :n_rows[i]].tobytes())
    return h.hexdigest()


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
    """Saves and restores `LoopState`s under `directory`, keeping the last `keep` steps.

    `sharded` matters in a multi-process run only: True, every process takes part in each
    save and restore (a collective: the same calls in the same order on every process), each
    writing and reading its own shards; False, process 0 alone reads and writes, with no
    other process taking part (process 0's checks before a run starts, its deletes)."""

    def __init__(self, directory: str, keep: int = 3, create: bool = True,
                 sharded: bool = False):
        ocp = _ocp()
        self.directory = os.path.abspath(directory)
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        extra = {}
        if jax.process_count() > 1 and not sharded:  # process 0 alone, the others not waited for
            extra["multiprocessing_options"] = ocp.options.MultiprocessingOptions(
                primary_host=0, active_processes={0})
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=create, enable_async_checkpointing=True, **extra,
        )
        self._ocp = ocp
        self._sharded = sharded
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
        """Starts an asynchronous save of `state` at step `tasks_done` (see `wait`).

        A `state` that spans several processes (`spans_processes`) is saved shard by shard,
        every process calling this with its own shards (a collective); its meta item is
        process 0's `meta` (the others' is not written)."""
        if spans_processes(state):
            leaves, structure = named_leaves(state)
            digest = {"digest": ROWS, "leaves_sha256": rows_digest(leaves)}
        else:
            leaves, structure = flatten_state(state)
            digest = {"leaves_sha256": leaves_digest(leaves)}
        meta = dict(meta, format_version=FORMAT_VERSION, tasks_done=int(tasks_done),
                    structure=structure, **digest)
        ocp = self._ocp
        with self._together(f"the checkpoint at task {int(tasks_done)}"):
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

    def resolve_step(self, step: Optional[int] = None) -> int:
        """`step` (default the latest) if it is a kept checkpoint; else a CheckpointError naming
        the steps there are."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; "
                                  f"available: {steps}")
        return step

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

        Each leaf is restored onto the devices of `target`'s leaf (its `sharding`; numpy: this
        process's first device), so a target sharded over several processes is a collective:
        each process reads its own shards, checks the `"rows"` digest with the others, and
        gets its shards back; on one process any checkpoint restores whole. A checkpoint with
        the whole-bytes digest (written by one process) is read whole by every process and
        returned as local arrays (the caller shards them: `devices.shard_leading`).

        Raises CheckpointError if there is no checkpoint, if the checkpoint's structure differs
        from `target`'s, or if its bytes do not match the digest recorded at save time (on
        every process alike).
        """
        step = self.resolve_step(step)
        meta = self.read_meta(step)
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"checkpoint {self._where(step)} has format version "
                                  f"{meta.get('format_version')}, expected {FORMAT_VERSION}")
        leaves_t, struct_t = named_leaves(target)
        struct_c = meta.get("structure", {})
        legacy = struct_c != struct_t and _without_optional(struct_t) == struct_c
        resized = struct_c != struct_t and not legacy and _ring_resized(struct_c, struct_t)
        if struct_c != struct_t and not legacy and not resized:
            diffs = [f"{p}: {s}/{d}" for p, s, d in zip(
                struct_c.get("paths", []), struct_c.get("shapes", []), struct_c.get("dtypes", []))
                if [p, s, d] not in [list(x) for x in zip(struct_t["paths"], struct_t["shapes"],
                                                          struct_t["dtypes"])]]
            raise CheckpointError(
                f"checkpoint {self._where(step)} does not match this run's state structure "
                f"({len(struct_c.get('paths', []))} vs {len(struct_t['paths'])} leaves; "
                f"first differences: {diffs[:3]}); was it written by another config or code "
                f"version?")
        rows = meta.get("digest") == ROWS
        # Whole-bytes digests need each leaf whole: on several processes each reads it all.
        whole = devices.replicated() if devices.multi_process() and (
            legacy or resized or not rows) else None
        by_path = dict(zip(struct_t["paths"], leaves_t.values()))
        abstract = {f"leaf_{i:05d}": jax.ShapeDtypeStruct(
            tuple(shape), np.dtype(dtype), sharding=whole or _sharding_of(by_path[path]))
            for i, (path, shape, dtype) in enumerate(zip(struct_c["paths"], struct_c["shapes"],
                                                         struct_c["dtypes"]))}
        ocp = self._ocp
        failed = None
        try:
            with self._together(f"the restore of the checkpoint at task {step}"):
                out = self._mngr.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract)))
            leaves = dict(out.state)
        except Exception as e:
            failed = short_error(e)
        # Several processes: one verdict for all (collectives), so none waits for another
        # that gave up.
        if devices.any_process(failed is not None):
            mute_closed_loop_noise()
            self.close(quiet=True)
            raise CheckpointError(
                f"checkpoint {self._where(step)} is corrupted or incomplete: "
                f"{failed or 'another process could not read its shards'}"
                + self._others(step, self.steps())) from None
        if whole is not None or not rows:  # this process's copy of each leaf, whole
            leaves = {k: devices.whole_here(v) for k, v in leaves.items()}
        digest = rows_digest(leaves) if rows else leaves_digest(leaves)  # every process
        if devices.any_process(set(leaves) != set(abstract)
                               or digest != meta.get("leaves_sha256")):
            raise CheckpointError(
                f"checkpoint {self._where(step)} is corrupted: its arrays do not match the "
                f"SHA-256 recorded when it was saved" + self._others(step, self.steps()))
        if legacy:
            leaves = _fill_optional(struct_c, struct_t, leaves, leaves_t)
        if resized:
            leaves = _resize_ring(struct_t, leaves)
        treedef = jax.tree_util.tree_structure(target)
        state = jax.tree_util.tree_unflatten(treedef, [
            leaves[k] if isinstance(leaves[k], jax.Array) else jax.numpy.asarray(leaves[k])
            for k in sorted(leaves)])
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

    def _together(self, what: str):
        """A save or restore every process makes (orbax's barriers), marked for the peers'
        deadline (`peers.collective`); a context doing nothing on one process."""
        import contextlib

        from pblrl_jax.runs import peers

        if self._sharded and devices.multi_process():
            return peers.collective(what, strict=False)
        return contextlib.nullcontext()

    def _where(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def _others(self, step: int, steps: list) -> str:
        older = [s for s in steps if s < step]
        if not older:
            return ""
        return (f"; older checkpoints exist at tasks {older}: `pblrl resume "
                f"{os.path.dirname(os.path.dirname(self.directory + os.sep))} --step {older[-1]}` continues from one (metrics past it are dropped)")


def _sharding_of(leaf) -> jax.sharding.Sharding:
    """Where a restored leaf goes: where the target's `leaf` is, else this process's first
    device. Always named: without it, orbax restores a checkpoint saved by several processes
    onto their topology and refuses on one ("Topology mismatch")."""
    if isinstance(leaf, jax.Array):
        return leaf.sharding
    return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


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
    from pblrl_jax.core.methods import pblrl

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


_RING = ".method.history."


def _ring_resized(struct_c: dict, struct_t: dict) -> bool:
    """Whether the checkpoint differs from the target only in the length of PB-LRL's prior
    ring (axis 1 of its leaves: `prior_history` changed, which a resume may do)."""
    if struct_c.get("paths") != struct_t["paths"] or struct_c.get("dtypes") != struct_t["dtypes"]:
        return False
    for p, a, b in zip(struct_t["paths"], struct_c["shapes"], struct_t["shapes"]):
        if list(a) != list(b) and not (p.startswith(_RING) and not p.endswith(".count")
                                       and len(a) == len(b) >= 2
                                       and a[:1] + a[2:] == b[:1] + b[2:]):
            return False
    return True


def _resize_ring(struct_t: dict, leaves: dict) -> dict:
    """The checkpoint's leaves with PB-LRL's prior ring resized to the target's length
    (`methods.pblrl.resize_history`)."""
    from pblrl_jax.core.methods import pblrl

    names = {p: f"leaf_{i:05d}" for i, p in enumerate(struct_t["paths"]) if p.startswith(_RING)}
    r = next(s[1] for p, s in zip(struct_t["paths"], struct_t["shapes"])
             if p == _RING + "start")
    ring = pblrl.resize_history({p: leaves[n] for p, n in names.items()}, r)
    return {**leaves, **{names[p]: v for p, v in ring.items()}}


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
