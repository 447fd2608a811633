"""LunarLander in pure JAX: a port of gymnasium's LunarLander-v3 (discrete), validated against Box2D.

Physics (see docs/LUNARLANDER.md):
- The lander (hull + two legs) flies as one rigid body with the composite mass, centre of mass and
  inertia of gymnasium's bodies (hull: LANDER_POLY at density 5, legs: 4x16 px boxes at density 1),
  recomputed from the current leg angles. Box2D's joints are stiff enough in flight that the hull and
  legs move together; engine impulses act on that body (Box2D applies them to the hull and the joint
  solve spreads them over hull and legs, conserving momentum).
- Each leg is a massless link on a revolute joint at the hull origin with a max-torque motor
  (40 N m, speed 0.3 rad/s toward the lower limit) and gymnasium's limits. A leg is rigid while the
  ground's torque about its joint stays under 40 N m (or it sits on its upper limit); beyond that the
  contact impulse is capped at 40 N m worth and the leg swings open just fast enough to keep its
  foot on the ground.
- Contacts: the 6 hull vertices and the 2 bottom corners of each leg against the piecewise-linear
  terrain, a velocity-level sequential-impulse solve (Gauss-Seidel) with speculative margins (no
  tunnelling), friction sqrt(f_a f_b), Box2D's 2 cm skin and 5 mm slop, Baumgarte 0.2.
- Gravity and engine impulses act once per frame before the substeps, so free flight integrates
  exactly like Box2D's single semi-implicit step of 1/50 s.
- Box2D's first step (legs snapping onto their joints under the random initial force) is replaced
  by fits to paired Box2D resets (scripts/make_lunar_reference.py).
- Sleep: every body below 0.01 m/s and 2 deg/s for 0.5 s -> "not awake" -> +100, terminated.

Observation, reward shaping, fuel costs and termination follow gymnasium's lunar_lander.py.
`reward_mode`: 0 = gymnasium's reward, 1 = goal sparse (0 per step, -100 when |x| >= 1, and
100 exp(-|x - x_goal|) when the episode ends by crash or rest), 2 = goal dense (gymnasium's
reward whose shaping measures the distance to (x_goal, 0) instead of to the helipad).
Observations never contain x_goal.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from envs.family import (BenchHints, TaskFamily, check_choice, check_number, check_order,
                         clipped_return_bounds)

# --- gymnasium constants -------------------------------------------------------------------------
FPS = 50
DT = 1.0 / FPS
SCALE = 30.0
MAIN_ENGINE_POWER = 13.0
SIDE_ENGINE_POWER = 0.6
INITIAL_RANDOM = 1000.0
LANDER_POLY = [(-14, +17), (-17, 0), (-17, -10), (+17, -10), (+17, 0), (+14, +17)]
LEG_AWAY, LEG_DOWN, LEG_W, LEG_H = 20, 18, 2, 8
LEG_SPRING_TORQUE = 40.0
SIDE_ENGINE_HEIGHT, SIDE_ENGINE_AWAY, MAIN_ENGINE_Y_LOCATION = 14, 12, 4
VIEWPORT_W, VIEWPORT_H = 600, 400
W = VIEWPORT_W / SCALE
H = VIEWPORT_H / SCALE
CHUNKS = 11
HELIPAD_Y = H / 4
GRAVITY = -10.0

# --- Box2D constants -----------------------------------------------------------------------------
SKIN = 0.02  # polygon radius + edge radius (2 * b2_polygonRadius)
SLOP = 0.005  # b2_linearSlop
BAUMGARTE = 0.2
LIN_SLEEP_TOL = 0.01
ANG_SLEEP_TOL = 2.0 / 180.0 * np.pi
TIME_TO_SLEEP = 0.5
MU_HULL = float(np.sqrt(0.1 * 0.1))  # hull 0.1, ground 0.1
MU_LEG = float(np.sqrt(0.2 * 0.1))  # legs use Box2D's default 0.2
LOWER, UPPER = 0.4, 0.9  # leg opening u in [0.4, 0.9] (joint angle +u for legs[0], -u for legs[1])
MOTOR_SPEED = 0.3

# --- Box2D's first step, fitted on 20 paired resets (max residuals ~1e-6 m, 1e-6 m/s) ---------------
# hull origin after reset = (10 + PX*F_x, Y0 + PY*F_y); hull COM velocity = (VX*F_x, VY*F_y - 0.2)
# (= (0.9736, 0.9713) F dt / m_hull + g dt); angle = A0 + AX*F_x; angular velocity = WX*F_x;
# leg opening u = U0 + UX*F_x (legs[0]) and U1 + UX1*F_x (legs[1]), i.e. +-0.542 rad.
FIT = dict(
    PX=7.98264136e-05, Y0=1.33354686e01, PY=8.06628509e-05, VX=4.04279884e-03, VY=4.03316128e-03,
    VY0=-1.99999800e-01, A0=6.61564523e-06, AX=-9.24993012e-06, WX=-4.57877096e-04,
    U0=5.41880930e-01, UX0=-2.73614092e-06, U1=5.42154760e-01, UX1=2.75996397e-06,
)


# Box2D's transient goes on in the second step (the joints are still settling): a velocity kick
# applied at the start of step 1, fitted on the same resets (see docs/LUNARLANDER.md).
KICK = dict(VX=-5.60e-06, VY=-3.8e-07, VY0=7.479e-03, WX=5.32e-06)
# Leg openings after that second step (the legs move at 0.285-0.314 rad/s in it, 0.3 after).
U_STEP1 = ((5.35897163e-01, -2.72094248e-06, 3.01039432e-07),
           (5.36172923e-01, 2.72221022e-06, 3.04070012e-07))


def _polygon_mass(poly: np.ndarray, density: float):
    """Area-weighted mass, centroid and inertia about the centroid of a convex polygon."""
    area, cx, cy, inertia0 = 0.0, 0.0, 0.0, 0.0
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        cr = x1 * y2 - x2 * y1
        area += cr / 2
        cx += (x1 + x2) * cr / 6
        cy += (y1 + y2) * cr / 6
        inertia0 += cr * (x1 * x1 + x1 * x2 + x2 * x2 + y1 * y1 + y1 * y2 + y2 * y2) / 12
    c = np.array([cx / area, cy / area])
    m = density * area
    return m, c, density * inertia0 - m * float(c @ c)


HULL_POLY = np.array(LANDER_POLY, np.float64) / SCALE
M_HULL, C_HULL, I_HULL = _polygon_mass(HULL_POLY, 5.0)  # 4.8167 kg, (0, 0.10131), 0.78388
_LW, _LH = LEG_W / SCALE, LEG_H / SCALE
M_LEG = 4 * _LW * _LH * 1.0
I_LEG = M_LEG * ((2 * _LW) ** 2 + (2 * _LH) ** 2) / 12
M_TOT = M_HULL + 2 * M_LEG
# legs[0] is gymnasium's i = -1 (on the +x side), legs[1] is i = +1.
_LEG_I = np.array([-1.0, 1.0])
ANCHOR_B = np.stack([_LEG_I * LEG_AWAY / SCALE, np.full(2, LEG_DOWN / SCALE)], -1)  # [2, 2]
SIGMA = np.array([1.0, -1.0])  # d(relative leg angle)/du
FOOT = np.array([[-_LW, -_LH], [_LW, -_LH]])  # bottom corners in the leg frame


@struct.dataclass
class EnvParams(environment.EnvParams):
    x_goal: float = 0.0
    reward_mode: int = 0  # 0 gymnasium, 1 goal sparse, 2 goal dense
    max_steps_in_episode: int = 1000


@struct.dataclass
class EnvState:
    com: jax.Array  # f32[2] composite centre of mass (world)
    vel: jax.Array  # f32[2] its velocity
    angle: jax.Array  # hull angle
    omega: jax.Array  # angular velocity
    leg_u: jax.Array  # f32[2] leg opening in [0.4, 0.9]
    terrain_y: jax.Array  # f32[11] smoothed terrain heights at chunk_x
    prev_shaping: jax.Array
    sleep_time: jax.Array
    contact: jax.Array  # f32[2] leg ground contact (as in the last observation)
    leg_rate: jax.Array  # f32[2] du/dt over the last substep
    kick: jax.Array  # f32[5] (dv_x, dv_y, dw, du_0/dt, du_1/dt) of Box2D's reset transient, step 1
    first: jax.Array  # bool, the first step after reset (kick pending)
    time: int = 0


def _rot(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s], [s, c]])


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _perp(w, r):  # w x r for scalar w
    return jnp.asarray(w)[..., None] * jnp.stack([-r[..., 1], r[..., 0]], -1)


def _leg_frames(leg_u):
    """Relative leg angles, leg centres (hull frame, origin = joints) and their rotations."""
    phi = SIGMA * (leg_u - 0.05)  # legs[0]: -0.05 + u, legs[1]: 0.05 - u
    c, s = jnp.cos(phi), jnp.sin(phi)
    rots = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)  # [2, 2, 2]
    centres = -jnp.einsum("kij,kj->ki", rots, ANCHOR_B)
    return phi, centres, rots


def mass_properties(leg_u):
    """Composite COM (hull frame) and inertia about it for leg openings `leg_u`."""
    _, centres, _ = _leg_frames(leg_u)
    rc = (M_HULL * jnp.asarray(C_HULL) + M_LEG * centres.sum(0)) / M_TOT
    inertia = (
        I_HULL + M_HULL * jnp.sum((C_HULL - rc) ** 2) + 2 * I_LEG
        + M_LEG * jnp.sum((centres - rc) ** 2)
    )
    return rc, inertia


def _body_points(state: EnvState):
    """World positions of the 6 hull vertices and the 4 leg feet, and the hull origin."""
    rot = _rot(state.angle)
    rc, inertia = mass_properties(state.leg_u)
    origin = state.com - rot @ rc
    _, centres, rots = _leg_frames(state.leg_u)
    feet_hull = centres[:, None, :] + jnp.einsum("kij,nj->kni", rots, FOOT)  # [2, 2, 2]
    hull_pts = origin + HULL_POLY @ rot.T
    feet = origin + feet_hull.reshape(4, 2) @ rot.T
    return origin, hull_pts, feet, rc, inertia


def body_polygons(state: EnvState):
    """World outlines of the lander for drawing: (hull f32[6, 2], legs f32[2, 4, 2]), the hull's
    vertices and each leg box's corners (counter-clockwise), in metres."""
    rot = _rot(state.angle)
    origin, hull_pts, *_ = _body_points(state)
    _, centres, rots = _leg_frames(state.leg_u)
    box = jnp.array([[-_LW, -_LH], [_LW, -_LH], [_LW, _LH], [-_LW, _LH]])
    legs_hull = centres[:, None, :] + jnp.einsum("kij,nj->kni", rots, box)  # [2, 4, 2]
    return hull_pts, origin + legs_hull @ rot.T


def chunk_x() -> np.ndarray:
    """f64[CHUNKS]: the x (m) of the terrain heights `EnvState.terrain_y`."""
    return np.arange(CHUNKS) * (W / (CHUNKS - 1))


def _terrain(terrain_y, pts):
    """Gap (core distance minus the skin) and unit normal of each point against the terrain."""
    xs = jnp.arange(CHUNKS) * (W / (CHUNKS - 1))
    k = jnp.clip(jnp.floor(pts[:, 0] / (W / (CHUNKS - 1))).astype(jnp.int32), 0, CHUNKS - 2)
    x1, y1 = xs[k], terrain_y[k]
    dx, dy = xs[k + 1] - x1, terrain_y[k + 1] - y1
    ln = jnp.sqrt(dx * dx + dy * dy)
    n = jnp.stack([-dy / ln, dx / ln], -1)
    gap = (pts[:, 0] - x1) * n[:, 0] + (pts[:, 1] - y1) * n[:, 1] - SKIN
    return gap, n


def _terrain_in_polygon(terrain_y, poly):
    """Whether a terrain vertex lies within SKIN of the convex polygon `poly` (CCW, world)."""
    xs = jnp.arange(CHUNKS) * (W / (CHUNKS - 1))
    verts = jnp.stack([xs, terrain_y], -1)
    e = jnp.roll(poly, -1, axis=0) - poly
    nrm = jnp.stack([e[:, 1], -e[:, 0]], -1) / jnp.linalg.norm(e, axis=-1, keepdims=True)
    d = jnp.einsum("ej,vej->ve", nrm, verts[:, None, :] - poly[None])
    return jnp.any(jnp.max(d, axis=1) < SKIN)


def _contacts(state: EnvState):
    """(hull touches ground, f32[2] leg touches ground), as Box2D's listener sees them."""
    origin, hull_pts, feet, _, _ = _body_points(state)
    g_h, _ = _terrain(state.terrain_y, hull_pts)
    g_f, _ = _terrain(state.terrain_y, feet)
    hull = jnp.any(g_h < 0) | _terrain_in_polygon(state.terrain_y, hull_pts)
    legs = jnp.any(g_f.reshape(2, 2) < 0, axis=1)
    return hull, legs.astype(jnp.float32)


def _substep(
    state: EnvState, moving, first, kick_rate, budget, n_substeps: int, n_iterations: int,
    skip_free: bool = True,
) -> tuple[EnvState, jax.Array]:
    """One contact substep; `state.leg_rate` holds the legs' rates entering it."""
    h = DT / n_substeps
    origin, hull_pts, feet, rc, inertia = _body_points(state)
    pts = jnp.concatenate([hull_pts, feet])  # [10, 2]
    gap, n = _terrain(state.terrain_y, pts)
    t = jnp.stack([n[:, 1], -n[:, 0]], -1)
    r = pts - state.com
    a = pts - origin  # arm from the leg joint (hull origin)
    is_leg = np.array([False] * 6 + [True] * 4)
    leg_of = np.array([0] * 6 + [0, 0, 1, 1])
    mu = jnp.where(is_leg, MU_LEG, MU_HULL)
    c_sep = gap + SLOP
    vn_min = -c_sep / h * jnp.where(c_sep > 0, 1.0, BAUMGARTE)
    rn, rt = _cross(r, n), _cross(r, t)
    kn = 1.0 / (1.0 / M_TOT + rn * rn / inertia)
    kt = 1.0 / (1.0 / M_TOT + rt * rt / inertia)
    # Motor: the leg closes at MOTOR_SPEED for the whole frame if it started the frame above its
    # lower limit (Box2D's limit engages on the angle at the start of a step, so legs overshoot the
    # limit by up to 0.3 / FPS rad and stop there).
    u_rate = jnp.where(moving, jnp.where(first, kick_rate, -MOTOR_SPEED), 0.0)
    phi_rate = SIGMA * u_rate
    pr = jnp.where(is_leg, phi_rate[leg_of], 0.0)
    extra_v = _perp(pr, a)  # leg points move with the leg's own rotation
    # Opening torque about the joint per unit impulse along n / t (legs only).
    sig = jnp.where(is_leg, SIGMA[leg_of], 0.0)
    on, ot = sig * _cross(a, n), sig * _cross(a, t)
    # The motor's torque impulse per frame is 40 N m * dt (Box2D takes one step per frame, and
    # gravity's impulse arrives in the first substep): `budget` is what is left of it this frame.
    capped_leg = state.leg_u < UPPER - 1e-6

    def iterate(carry, _):
        # ln, lt as tuples of 10 per-point impulses: an array updated point by point is a
        # scatter per point under vmap
        v, w, ln, lt = carry
        ln, lt = list(ln), list(lt)
        for j in range(10):
            vp = v + _perp(w, r[j]) + extra_v[j]
            vn = vp @ n[j]
            new_ln = jnp.maximum(ln[j] - kn[j] * (vn - vn_min[j]), 0.0)
            # tangential velocity after the normal impulse
            dpn = (new_ln - ln[j]) * n[j]
            vt = (vp + dpn / M_TOT + _perp(_cross(r[j], dpn) / inertia, r[j])) @ t[j]
            lim = mu[j] * new_ln
            new_lt = jnp.clip(lt[j] - kt[j] * vt, -lim, lim)
            if is_leg[j]:
                other = j + 1 if j % 2 == 0 else j - 1
                torque_other = ln[other] * on[other] + lt[other] * ot[other]
                torque = new_ln * on[j] + new_lt * ot[j]
                k = leg_of[j]
                room = jnp.maximum(budget[k] - torque_other, 0.0)
                scale = jnp.where(
                    capped_leg[k] & (torque > room), room / jnp.maximum(torque, 1e-12), 1.0
                )
                new_ln, new_lt = new_ln * scale, new_lt * scale
            dp = (new_ln - ln[j]) * n[j] + (new_lt - lt[j]) * t[j]
            v = v + dp / M_TOT
            w = w + _cross(r[j], dp) / inertia
            ln[j], lt[j] = new_ln, new_lt
        return (v, w, tuple(ln), tuple(lt)), None

    # The sweeps change nothing unless some point gets an impulse in the first one: starting from
    # zero impulses, a point whose normal velocity is at or above its target gets none, so v and w
    # stay as they are for the next point and for every later sweep. `touching` asks that with a
    # margin far above rounding, so the sweeps run whenever they could act, and a lane in flight
    # skips them (under vmap the loop runs while any lane of the batch touches). The sweeps are
    # ~90% of a step's arithmetic, and a lander is in flight for most of an episode.
    vn0 = jnp.sum((state.vel + _perp(state.omega, r) + extra_v) * n, -1)
    touching = jnp.any(vn0 < vn_min + 1e-3 + 1e-5 * jnp.abs(vn_min)) | (not skip_free)
    zero = jnp.zeros(())

    def sweep(carry):
        i, v, w, ln, lt = carry
        (v, w, ln, lt), _ = iterate((v, w, ln, lt), None)
        return i + 1, v, w, ln, lt

    _, v, w, ln, lt = jax.lax.while_loop(
        lambda c: touching & (c[0] < n_iterations), sweep,
        (jnp.int32(0), state.vel, state.omega, (zero,) * 10, (zero,) * 10),
    )
    ln, lt = jnp.stack(ln), jnp.stack(lt)
    # Yield: a leg whose torque reached the cap opens just fast enough to keep its feet out.
    vp = v + _perp(w, r) + extra_v
    vn = jnp.sum(vp * n, -1)
    dvn_du = sig * jnp.sum(_perp(jnp.ones(10), a) * n, -1)
    need = jnp.where(
        is_leg & (ln > 0) & (dvn_du > 1e-6), (vn_min - vn) / jnp.maximum(dvn_du, 1e-6), 0.0
    )
    need = jnp.maximum(need, 0.0)
    torque_leg = (ln * on + lt * ot)[6:].reshape(2, 2).sum(1)
    yielding = capped_leg & (torque_leg >= budget * (1 - 1e-3))
    open_rate = jnp.where(yielding, need[6:].reshape(2, 2).max(1), 0.0)
    u_dot = u_rate + open_rate
    new_u = jnp.clip(state.leg_u + u_dot * h, LOWER - MOTOR_SPEED * DT, UPPER)
    u_dot = (new_u - state.leg_u) / h
    # Angular momentum: a leg that speeds up or stops about its joint spins the hull back.
    _, centres, _ = _leg_frames(state.leg_u)
    coupling = I_LEG + M_LEG * jnp.sum((centres - rc) * centres, -1)
    w = w - jnp.sum(coupling * SIGMA * (u_dot - state.leg_rate)) / inertia
    new = state.replace(
        com=state.com + v * h, vel=v, angle=state.angle + w * h, omega=w, leg_u=new_u,
        leg_rate=u_dot,
    )
    return new, jnp.maximum(torque_leg, 0.0)


def _hull_velocity(state: EnvState):
    """Velocity of the hull's COM: rigid motion plus the recoil of the moving legs."""
    rc, _ = mass_properties(state.leg_u)
    _, centres, _ = _leg_frames(state.leg_u)
    rot = _rot(state.angle)
    dcom = (M_LEG / M_TOT) * jnp.sum(_perp(SIGMA * state.leg_rate, centres), 0)
    return state.vel + _perp(state.omega, rot @ (C_HULL - rc)) - rot @ dcom


def _observe(state: EnvState, contact):
    origin, *_ = _body_points(state)
    vel = _hull_velocity(state)
    return jnp.stack([
        (origin[0] - W / 2) / (W / 2),
        (origin[1] - (HELIPAD_Y + LEG_DOWN / SCALE)) / (H / 2),
        vel[0] * (W / 2) / FPS,
        vel[1] * (H / 2) / FPS,
        state.angle,
        20.0 * state.omega / FPS,
        contact[0],
        contact[1],
    ]).astype(jnp.float32)


def _shaping(obs, params: EnvParams):
    x_ref = jnp.where(params.reward_mode == 2, params.x_goal, 0.0)
    dx = obs[0] - x_ref
    return (
        -100 * jnp.sqrt(dx * dx + obs[1] * obs[1])
        - 100 * jnp.sqrt(obs[2] * obs[2] + obs[3] * obs[3])
        - 100 * jnp.abs(obs[4]) + 10 * obs[6] + 10 * obs[7]
    )


def terrain_from_heights(heights):
    """gymnasium's terrain: 12 raw heights -> 11 smoothed heights at chunk_x (flat helipad)."""
    hts = jnp.asarray(heights, jnp.float32)
    hts = hts.at[CHUNKS // 2 - 2: CHUNKS // 2 + 3].set(HELIPAD_Y)
    idx = jnp.arange(CHUNKS)
    return 0.33 * (hts[idx - 1] + hts[idx] + hts[idx + 1])  # hts[-1] wraps, as in Python


def heuristic(obs):
    """gymnasium's `heuristic` (discrete) in JAX."""
    angle_targ = jnp.clip(obs[0] * 0.5 + obs[2] * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * jnp.abs(obs[0])
    angle_todo = (angle_targ - obs[4]) * 0.5 - obs[5] * 1.0
    hover_todo = (hover_targ - obs[1]) * 0.5 - obs[3] * 0.5
    legs = (obs[6] != 0) | (obs[7] != 0)
    angle_todo = jnp.where(legs, 0.0, angle_todo)
    hover_todo = jnp.where(legs, -obs[3] * 0.5, hover_todo)
    return jnp.where(
        (hover_todo > jnp.abs(angle_todo)) & (hover_todo > 0.05), 2,
        jnp.where(angle_todo < -0.05, 3, jnp.where(angle_todo > 0.05, 1, 0)),
    ).astype(jnp.int32)


class LunarLander(environment.Environment):
    """gymnasium LunarLander-v3 (discrete, no wind) in JAX; reward per `EnvParams.reward_mode`."""

    # Static traits read by `pblrl_jax.core.rollout.rollout`: the key draws engine dispersion, and
    # episodes end on landing, crash or leaving the screen.
    stochastic_step = True
    never_terminates = False

    def __init__(self, reward_mode: int = 0, n_substeps: int = 4, n_iterations: int = 8,
                 skip_free: bool = True):
        super().__init__()
        self._reward_mode = reward_mode
        self.n_substeps = n_substeps  # contact substeps per frame (static)
        self.n_iterations = n_iterations  # Gauss-Seidel sweeps per substep (static)
        # Skip a substep's sweeps when no point can get an impulse (static; the result is the
        # same either way, False runs every sweep, as a reference for the tests).
        self.skip_free = skip_free

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(reward_mode=self._reward_mode)

    def reset_explicit(self, heights, init_force, params: EnvParams):
        """Reset from gymnasium's draws: 12 raw terrain heights and the initial force (N)."""
        f = jnp.asarray(init_force, jnp.float32)
        terrain_y = terrain_from_heights(heights)
        angle = FIT["A0"] + FIT["AX"] * f[0]
        omega = FIT["WX"] * f[0]
        leg_u = jnp.stack([FIT["U0"] + FIT["UX0"] * f[0], FIT["U1"] + FIT["UX1"] * f[0]])
        origin = jnp.stack([W / 2 + FIT["PX"] * f[0], FIT["Y0"] + FIT["PY"] * f[1]])
        hull_v = jnp.stack([FIT["VX"] * f[0], FIT["VY"] * f[1] + FIT["VY0"]])
        rc, _ = mass_properties(leg_u)
        rot = _rot(angle)
        zero = jnp.zeros((), jnp.float32)
        u1 = jnp.stack([c0 + cx * f[0] + cy * f[1] for c0, cx, cy in U_STEP1])
        kick = jnp.concatenate([
            jnp.stack([KICK["VX"] * f[0], KICK["VY"] * f[1] + KICK["VY0"], KICK["WX"] * f[0]]),
            (u1 - leg_u) / DT,
        ])
        state = EnvState(
            com=origin + rot @ rc, vel=jnp.zeros(2), angle=angle, omega=omega, leg_u=leg_u,
            terrain_y=terrain_y, prev_shaping=zero, sleep_time=zero, contact=jnp.zeros(2),
            leg_rate=jnp.full((2,), -MOTOR_SPEED), kick=kick, first=jnp.array(True), time=0,
        )
        state = state.replace(vel=hull_v - (_hull_velocity(state) - state.vel))
        obs = _observe(state, state.contact)
        return obs, state.replace(prev_shaping=_shaping(obs, params))

    def reset_env(self, key: jax.Array, params: EnvParams):
        k1, k2 = jax.random.split(key)
        heights = jax.random.uniform(k1, (CHUNKS + 1,), minval=0.0, maxval=H / 2)
        force = jax.random.uniform(k2, (2,), minval=-INITIAL_RANDOM, maxval=INITIAL_RANDOM)
        return self.reset_explicit(heights, force, params)

    def step_env(self, key: jax.Array, state: EnvState, action: Any, params: EnvParams):
        disp = jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)
        return self.step_explicit(state, action, disp, params)

    def step_explicit(self, state: EnvState, action, dispersion, params: EnvParams):
        """One step with the two dispersion draws given (uniform(-1, 1), before / SCALE)."""
        action = jnp.asarray(action, jnp.int32)
        d = jnp.asarray(dispersion, jnp.float32) / SCALE
        # Box2D's contact listener runs at the start of world.Step, on the previous positions.
        hull_hit, contact = _contacts(state)
        origin, *_ = _body_points(state)
        _, inertia = mass_properties(state.leg_u)
        tip = jnp.stack([jnp.sin(state.angle), jnp.cos(state.angle)])
        side = jnp.stack([-tip[1], tip[0]])
        m_on = (action == 2).astype(jnp.float32)
        s_on = ((action == 1) | (action == 3)).astype(jnp.float32)
        direction = (action - 2).astype(jnp.float32)
        # main engine
        mo = MAIN_ENGINE_Y_LOCATION / SCALE + 2 * d[0]
        om = jnp.stack([tip[0] * mo + side[0] * d[1], -tip[1] * mo - side[1] * d[1]])
        pm = origin + om
        jm = -om * MAIN_ENGINE_POWER * m_on
        # side engines
        so = 3 * d[1] + direction * SIDE_ENGINE_AWAY / SCALE
        os_ = jnp.stack([tip[0] * d[0] + side[0] * so, -tip[1] * d[0] - side[1] * so])
        ps = origin + os_ + jnp.stack([-tip[0] * 17 / SCALE, tip[1] * SIDE_ENGINE_HEIGHT / SCALE])
        js = -os_ * SIDE_ENGINE_POWER * s_on
        kick = jnp.where(state.first, state.kick, 0.0)
        vel = state.vel + (jm + js) / M_TOT + jnp.array([0.0, GRAVITY * DT]) + kick[:2]
        omega = state.omega + (_cross(pm - state.com, jm) + _cross(ps - state.com, js)) / inertia
        s = state.replace(vel=vel, omega=omega + kick[2], first=jnp.array(False))

        moving = state.leg_u > LOWER

        def sub(carry, _):
            st, budget = carry
            st, used = _substep(
                st, moving, state.first, state.kick[3:], budget, self.n_substeps,
                self.n_iterations, self.skip_free,
            )
            return (st, jnp.maximum(budget - used, 0.0)), None

        budget0 = jnp.full((2,), LEG_SPRING_TORQUE * DT)
        (s, _), _ = jax.lax.scan(sub, (s, budget0), None, length=self.n_substeps)
        u_dot = s.leg_rate
        # Sleep: every body (hull and both legs) slow.
        hull_v = _hull_velocity(s)
        _, centres, _ = _leg_frames(s.leg_u)
        rot = _rot(s.angle)
        rc, _ = mass_properties(s.leg_u)
        leg_w = s.omega + SIGMA * u_dot
        leg_v = (
            s.vel + _perp(s.omega, (centres - rc) @ rot.T)
            + _perp(SIGMA * u_dot, centres @ rot.T)
        )
        slow = (
            (jnp.sum(hull_v ** 2) <= LIN_SLEEP_TOL ** 2)
            & (s.omega ** 2 <= ANG_SLEEP_TOL ** 2)
            & jnp.all(jnp.sum(leg_v ** 2, -1) <= LIN_SLEEP_TOL ** 2)
            & jnp.all(leg_w ** 2 <= ANG_SLEEP_TOL ** 2)
        )
        sleep_time = jnp.where(slow, s.sleep_time + DT, 0.0)
        asleep = sleep_time >= TIME_TO_SLEEP

        obs = _observe(s, contact)
        shaping = _shaping(obs, params)
        reward = shaping - state.prev_shaping - 0.30 * m_on - 0.03 * s_on
        out = jnp.abs(obs[0]) >= 1.0
        crash = hull_hit | out
        terminated = crash | asleep
        reward = jnp.where(crash, -100.0, reward)
        reward = jnp.where(asleep, 100.0, reward)
        goal = 100.0 * jnp.exp(-jnp.abs(obs[0] - params.x_goal))
        sparse = jnp.where(out, -100.0, jnp.where(terminated, goal, 0.0))
        reward = jnp.where(params.reward_mode == 1, sparse, reward)
        s = s.replace(
            prev_shaping=shaping, sleep_time=sleep_time, contact=contact, leg_rate=u_dot,
            time=state.time + 1,
        )
        info = {"hull_contact": hull_hit, "asleep": asleep, "out_of_bounds": out}
        return obs, s, reward.astype(jnp.float32), terminated, info

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        return state.sleep_time >= TIME_TO_SLEEP

    @property
    def name(self) -> str:
        return "LunarLander-Goal" if self._reward_mode else "LunarLander"

    @property
    def num_actions(self) -> int:
        return 4

    def action_space(self, params: EnvParams | None = None):
        return spaces.Discrete(4)

    def observation_space(self, params: EnvParams):
        high = jnp.array([2.5, 2.5, 10.0, 10.0, 2 * jnp.pi, 10.0, 1.0, 1.0], jnp.float32)
        low = jnp.concatenate([-high[:6], jnp.zeros(2, jnp.float32)])
        return spaces.Box(low, high, (8,), jnp.float32)


# gymnasium's (dense) reward has no derivable return bound: shaping differences are unbounded in
# principle and large at impacts. Measured over 64 episodes each of random, constant-engine and
# alternating open-loop actions (300 steps): non-terminal steps range from -74 to +217 (contact
# shaping), 99.8% within [-41, 194]; returns from -3242 to +159; the terminal step is -100 (crash)
# or +100 (rest). So the cost clips each non-final step's reward into DENSE_STEP_RANGE and the
# final one into DENSE_FINAL_RANGE; the clipped return's bounds then follow from the ranges
# (-1595, 1595 at 300 steps). The range is wide, so costs of realistic returns sit near 0.5: exact,
# not tight. `pblrl certify` reports the fraction of steps clipped.
DENSE_STEP_RANGE = (-5.0, 5.0)
DENSE_FINAL_RANGE = (-100.0, 100.0)
# The goal reward of the authors' code: 0 per step, -100 when |x| >= 1, 100 exp(-|x - x_goal|)
# at the end: every return lies in [-100, 100].
SPARSE_BOUNDS = (-100.0, 100.0)
REWARDS = {"sparse": 1, "dense": 2}
# `pblrl bench`: smaller batches than CartPole's (a step costs ~10x more), and the loop's target
# of 0.5 s per task at 10 seeds (Fig 4's setting; docs/LUNARLANDER.md).
BENCH = BenchHints(reference=("gymnasium", "LunarLander-v3"),
                   sizes=(("env_batch", 256), ("env_steps", 200), ("tasks", 10)),
                   task_seconds=(10, 0.5))
_ENVS: dict = {}


def _env(reward_mode: int) -> LunarLander:
    """One env per reward mode, so every family shares the jit caches."""
    if reward_mode not in _ENVS:
        _ENVS[reward_mode] = LunarLander(reward_mode=reward_mode)
    return _ENVS[reward_mode]


def lunarlander(max_steps: int = 300) -> TaskFamily:
    """gymnasium's LunarLander-v3 as a one-task family (no task parameter)."""
    env = _env(0)
    base = env.default_params.replace(max_steps_in_episode=max_steps)
    return TaskFamily(
        name="lunarlander", env=env, sample_params=lambda key: base,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=clipped_return_bounds(max_steps, DENSE_STEP_RANGE, DENSE_FINAL_RANGE),
        max_steps=max_steps, kwargs={},
        reward_range=DENSE_STEP_RANGE, final_reward_range=DENSE_FINAL_RANGE, bench=BENCH,
    )


def lunarlander_goal(max_steps: int = 300, goal_low: float = -1.0, goal_high: float = 1.0,
                     reward: str = "sparse") -> TaskFamily:
    """LunarLander-Goal: x_goal ~ U(goal_low, goal_high) in observation units.

    reward="sparse" (the authors'): 0 per step, -100 when |x| >= 1, 100 exp(-|x - x_goal|) when
    the episode ends by crash or rest; exact bounds (-100, 100). reward="dense": gymnasium's
    reward with the shaping measured to (x_goal, 0), clipped per step inside the cost
    (`DENSE_STEP_RANGE`, `DENSE_FINAL_RANGE`).
    """
    fam = "lunarlander-goal"
    goal_low = check_number(fam, "goal_low", goal_low)
    goal_high = check_number(fam, "goal_high", goal_high)
    check_order(fam, "goal_low", goal_low, "goal_high", goal_high)
    check_choice(fam, "reward", reward, REWARDS)
    env = _env(REWARDS[reward])
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> EnvParams:
        return base.replace(x_goal=jax.random.uniform(key, (), jnp.float32, goal_low, goal_high))

    dense = reward == "dense"
    return TaskFamily(
        name=fam, env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=(clipped_return_bounds(max_steps, DENSE_STEP_RANGE, DENSE_FINAL_RANGE)
                       if dense else SPARSE_BOUNDS), max_steps=max_steps,
        kwargs={"goal_low": goal_low, "goal_high": goal_high, "reward": reward},
        reward_range=DENSE_STEP_RANGE if dense else None,
        final_reward_range=DENSE_FINAL_RANGE if dense else None, bench=BENCH,
    )
