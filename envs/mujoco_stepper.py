"""MuJoCo C on the host for any MuJoCo model: `MuJoCoStepper` steps a batch of (qpos, qvel)
states `frame_skip` substeps with each row's control held, and `host_physics_step` calls it
from traced code through `jax.pure_callback` (one host call per batched env step).

This is the "mujoco" backend of every MuJoCo family here (Swimmer-Vel, the `brax/<env>`
families): a family gets it by handing its model to `MuJoCoStepper`. Each row starts from
time 0 and qacc_warmstart = 0 (as an MJX step rebuilt from (qpos, qvel) does) and is stepped
in float64; the results come back as float32.

Two paths, the same physics bit for bit (a test checks):
- (qpos, qvel) only: one `mujoco.rollout` call per batch, checks skipped, arrays preallocated.
- with `bodies` or `contact_forces`: a loop of `mj_step(m, d, frame_skip)` per row on a kept
  MjData, then `mj_rnePostConstraint` where contact forces are asked for, reading
  `d.xpos[bodies]` and `d.cfrc_ext` as gymnasium's MuJoCo envs read them after their step
  (`mujoco.rollout` returns neither). mj_step releases the GIL, so worker threads share it.
"""

from __future__ import annotations

import concurrent.futures
import copy
import os
import threading
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def full_physics_state(m: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """f64[B, 1 + nq + nv] mjSTATE_FULLPHYSICS rows (time 0, qpos, qvel) for qpos f[B, nq] and
    qvel f[B, nv]. Needs a model whose full physics state is only those (no act, history,
    mocap or plugin state), which `MuJoCoStepper` checks."""
    b = qpos.shape[0]
    state = np.zeros((b, 1 + m.nq + m.nv), np.float64)
    state[:, 1:1 + m.nq] = qpos
    state[:, 1 + m.nq:] = qvel
    return state


def stepping_model(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of `m` for the C stepper with the contact pipeline switched off where the model can
    have no contact (no geom with a nonzero contype or conaffinity, as in Swimmer): collision
    detection then finds nothing either way, so every step is bit-identical (a test checks) and
    ~10% cheaper. A model that can have contacts is copied unchanged."""
    m = copy.deepcopy(m)
    if not (np.any(m.geom_contype) or np.any(m.geom_conaffinity)):
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return m


class _Pool:
    """One `mujoco.rollout.Rollout` with its MjData (one per worker thread) and, per batch size,
    the model list and the preallocated input and output arrays of a checks-skipping call."""

    def __init__(self, m: mujoco.MjModel, frame_skip: int, threads: int):
        self.frame_skip = frame_skip
        self.runner = mujoco.rollout.Rollout(nthread=threads)
        self.data = [mujoco.MjData(m) for _ in range(max(threads, 1))]
        self.buffers: dict = {}

    def step(self, m: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray):
        """f64[B, 1 + nq + nv]: each row's state after `frame_skip` substeps."""
        b, k = qpos.shape[0], self.frame_skip
        bufs = self.buffers.get(b)
        if bufs is None:
            nstate = 1 + m.nq + m.nv
            bufs = self.buffers[b] = (
                [m] * b, np.zeros((b, nstate)), np.zeros((b, k, m.nu)),
                np.empty((b, k, nstate)), np.empty((b, k, m.nsensordata)))
        models, init, control, state, sensordata = bufs
        # Time stays 0 (column 0), as in full_physics_state.
        init[:, 1:1 + m.nq] = qpos
        init[:, 1 + m.nq:] = qvel
        control[:] = ctrl[:, None]  # held for the frame_skip substeps
        # No initial_warmstart: rollout starts each row from qacc_warmstart = 0, as MJX does.
        # skip_checks: the shapes and dtypes are this method's own (the checked path would
        # tile a [B, 1, nu] control itself; this one is [B, frame_skip, nu] already).
        self.runner.rollout(models, self.data, init, control, skip_checks=True,
                            nstep=k, state=state, sensordata=sensordata,
                            control_spec=mujoco.mjtState.mjSTATE_CTRL.value)
        return state[:, -1]


class _RowPool:
    """MjData per worker thread for the per-row path: rows stepped with `mj_step` one after
    another, split over `threads` workers (an executor) when there are several."""

    def __init__(self, m: mujoco.MjModel, frame_skip: int, threads: int,
                 bodies: np.ndarray, contact_forces: bool):
        self.frame_skip = frame_skip
        self.bodies = bodies
        self.contact_forces = contact_forces
        self.data = [mujoco.MjData(m) for _ in range(max(threads, 1))]
        self.executor = (concurrent.futures.ThreadPoolExecutor(threads) if threads > 1
                         else None)

    def _rows(self, m, d, lo, hi, qpos, qvel, ctrl, out):
        o_qpos, o_qvel, o_xpos, o_cfrc = out
        for i in range(lo, hi):
            d.time = 0.0
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            d.ctrl[:] = ctrl[i]
            d.qacc_warmstart[:] = 0.0
            mujoco.mj_step(m, d, self.frame_skip)
            o_qpos[i] = d.qpos
            o_qvel[i] = d.qvel
            if o_xpos is not None:
                o_xpos[i] = d.xpos[self.bodies]
            if o_cfrc is not None:
                mujoco.mj_rnePostConstraint(m, d)
                o_cfrc[i] = d.cfrc_ext

    def step(self, m, qpos, qvel, ctrl):
        """(qpos f64[B, nq], qvel f64[B, nv], xpos f64[B, len(bodies), 3] or None,
        cfrc_ext f64[B, nbody, 6] or None) after `frame_skip` substeps."""
        b = qpos.shape[0]
        out = (np.empty((b, m.nq)), np.empty((b, m.nv)),
               np.empty((b, len(self.bodies), 3)) if len(self.bodies) else None,
               np.empty((b, m.nbody, 6)) if self.contact_forces else None)
        if self.executor is None:
            self._rows(m, self.data[0], 0, b, qpos, qvel, ctrl, out)
            return out
        edges = np.linspace(0, b, len(self.data) + 1).astype(int)
        jobs = [self.executor.submit(self._rows, m, d, lo, hi, qpos, qvel, ctrl, out)
                for d, lo, hi in zip(self.data, edges[:-1], edges[1:])]
        for j in jobs:
            j.result()
        return out


class MuJoCoStepper:
    """The host side of the "mujoco" backend: `frame_skip` MuJoCo C steps of a batch of states.

    `stepper(qpos, qvel, ctrl)` takes f32[..., nq], f32[..., nv], f32[..., nu] with the same
    leading dims (any number, including none), steps each row from time 0 and
    qacc_warmstart = 0 with its control held for `frame_skip` substeps in float64, and returns
    float32 arrays with the input's leading dims: (qpos, qvel), then xpos [..., len(bodies), 3]
    if `bodies`, then cfrc_ext [..., nbody, 6] if `contact_forces` (`outputs` names them).
    Without extras one `mujoco.rollout` call steps the whole batch, with its checks skipped and
    its arrays preallocated per batch size (docs/SWIMMER.md measures what that saves); with
    extras each row is one `mj_step(m, d, frame_skip)`.

    Threads: rows are independent, so the result is bit-identical whatever the thread count. A
    batch of at least `min_rows` rows per worker is split over `threads` worker threads (one
    shared pool); smaller batches, and a call that finds the pool busy (the loop's seed
    groups, `driver.run_chunks(seed_groups=G)`, call in from G threads at once), step on the
    calling thread, so the cores are never oversubscribed and small batches do not pay the
    pool's hand-off.

    Pools are kept in a free list, not in a `threading.local`: XLA runs the callback on its own
    worker threads, whose Python thread state (a `_DummyThread`'s) is cleared when each call
    releases the GIL; that frees the thread's `threading.local` values, and freeing an MjData
    there segfaulted (seen in `PyThreadState_Clear`, flaky). A call takes a pool (or makes one
    when all are in use) and gives it back, so nothing is allocated per call once warm and no
    MjData is stepped by two calls at once.

    Args:
      m: the model (its options are the physics). The stepper steps `stepping_model(m)`,
        bit-identical to `m`.
      frame_skip: substeps per call (>= 1).
      threads: worker threads for large batches; "auto" (default): the cores this process may
        use (`available_cores`); 0 or 1: every batch on the calling thread.
      min_rows: rows per worker below which a batch stays on the calling thread.
      bodies: body ids whose `xpos` after the step is returned (as MuJoCo's data holds it
        after `mj_step`: from the kinematics of the last substep's last evaluation).
      contact_forces: also return `cfrc_ext` after `mj_rnePostConstraint`, as gymnasium's
        MuJoCo envs compute it after their step.
    """

    def __init__(self, m: mujoco.MjModel, frame_skip: int, threads: int | str = "auto",
                 min_rows: int = 16, bodies: Sequence[int] = (), contact_forces: bool = False):
        if threads == "auto":
            threads = available_cores()
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
            raise ValueError(f"threads={threads!r} is invalid: allowed an integer >= 0 or 'auto'")
        if isinstance(min_rows, bool) or not isinstance(min_rows, int) or min_rows < 1:
            raise ValueError(f"min_rows={min_rows!r} is invalid: allowed an integer >= 1")
        if isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1:
            raise ValueError(f"frame_skip={frame_skip!r} is invalid: allowed an integer >= 1")
        bodies = np.asarray(bodies, np.int64).reshape(-1)
        if bodies.size and (bodies.min() < 0 or bodies.max() >= m.nbody):
            raise ValueError(f"bodies={bodies.tolist()} is invalid: allowed body ids in "
                             f"[0, {m.nbody})")
        full = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        if full != 1 + m.nq + m.nv:
            raise ValueError(f"model's full physics state has {full} numbers: allowed only "
                             f"time, qpos, qvel ({1 + m.nq + m.nv})")
        self.model = stepping_model(m)
        self.frame_skip = frame_skip
        self.threads = threads if threads > 1 else 0
        self.min_rows = min_rows
        self.bodies = bodies
        self.contact_forces = bool(contact_forces)
        self.per_row = bool(bodies.size) or self.contact_forces
        self._free: list = []  # idle single-thread pools
        self._threaded = None  # the one multi-thread pool, made on first use
        self._threaded_busy = False
        self._lock = threading.Lock()

    @property
    def outputs(self) -> tuple[str, ...]:
        """The names of what a call returns, in order."""
        return (("qpos", "qvel") + (("xpos",) if self.bodies.size else ())
                + (("cfrc_ext",) if self.contact_forces else ()))

    @property
    def extra_shapes(self) -> tuple[tuple[int, ...], ...]:
        """The trailing shapes of the outputs after (qpos, qvel)."""
        return (((self.bodies.size, 3),) if self.bodies.size else ()) + (
            ((self.model.nbody, 6),) if self.contact_forces else ())

    def output_shapes(self, lead: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
        """The shape of each output for inputs with leading dims `lead`."""
        m = self.model
        return tuple(tuple(lead) + s for s in ((m.nq,), (m.nv,)) + self.extra_shapes)

    def _make_pool(self, threads: int):
        if self.per_row:
            return _RowPool(self.model, self.frame_skip, threads, self.bodies,
                            self.contact_forces)
        return _Pool(self.model, self.frame_skip, threads)

    def _take(self, rows: int):
        with self._lock:
            if self.threads and rows >= self.min_rows * self.threads and not self._threaded_busy:
                self._threaded_busy = True
                if self._threaded is None:
                    self._threaded = self._make_pool(self.threads)
                return self._threaded
            if self._free:
                return self._free.pop()
        return self._make_pool(0)

    def _give_back(self, pool) -> None:
        with self._lock:
            if pool is self._threaded:
                self._threaded_busy = False
            else:
                self._free.append(pool)

    def __call__(self, qpos, qvel, ctrl):
        m = self.model
        lead = np.shape(qpos)[:-1]
        qpos = np.asarray(qpos).reshape(-1, m.nq)
        qvel = np.asarray(qvel).reshape(-1, m.nv)
        ctrl = np.asarray(ctrl).reshape(-1, m.nu)
        pool = self._take(qpos.shape[0])
        try:
            if self.per_row:
                got = [x for x in pool.step(m, qpos, qvel, ctrl) if x is not None]
            else:
                last = pool.step(m, qpos, qvel, ctrl)
                got = [last[:, 1:1 + m.nq], last[:, 1 + m.nq:]]
            out = tuple(x.astype(np.float32).reshape(s)
                        for x, s in zip(got, self.output_shapes(lead)))
        finally:
            self._give_back(pool)
        return out


def host_physics_step(stepper, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array,
                      extra_shapes: Sequence[tuple[int, ...]] = ()) -> tuple[jax.Array, ...]:
    """`stepper(qpos, qvel, ctrl)` from traced code: one `jax.pure_callback`, float32 in and out.

    `stepper` is any host callable with a `MuJoCoStepper`'s contract; it returns arrays shaped
    like qpos and qvel, then one per entry of `extra_shapes` (trailing dims, after the leading
    dims of qpos: `MuJoCoStepper.extra_shapes`). vmap_method="broadcast_all": under nested vmap
    (seeds x episodes) the callback gets every argument with all the batch dims, [S, E, nq], in
    one host call (the stepper flattens them), instead of one call per row. Not differentiable
    (no JVP rule); under a GPU backend every call copies the batch to the host and back."""
    args = tuple(jnp.asarray(x, jnp.float32) for x in (qpos, qvel, ctrl))
    lead = args[0].shape[:-1]
    shapes = (args[0].shape, args[1].shape) + tuple(lead + tuple(s) for s in extra_shapes)
    out = tuple(jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes)
    return jax.pure_callback(stepper, out, *args, vmap_method="broadcast_all")
