"""Video frames of one episode: a drawer per task family turns an episode's env states into RGB
frames, uint8[n, HEIGHT, WIDTH, 3].

- CartPole (envs/cartpole.py): the track, cart and pole in 2-D, and the goal x_goal as a green
  line (CartPole-Goal), as gymnasium draws it (PIL, no pygame).
- LunarLander (envs/lunarlander.py): terrain, helipad flags, the lander's hull and legs, and the
  goal x_goal (LunarLander-Goal) as a green flag.
- Swimmer-Vel (envs/swimmer.py): MuJoCo's own renderer (`mujoco.Renderer`, the model's "track"
  camera) where an offscreen OpenGL context can be made (`MUJOCO_GL=egl`, set by `pblrl render`
  unless given), else a top-down 2-D projection of the three capsules from `mj_forward`. Both
  show where a body moving at exactly v_goal would be (a green marker).
- Any other family (gymnax/<id>, plug-ins): the observation over time, one line per coordinate
  each scaled by its largest |value| in the episode (a heat map past 12 coordinates), with a
  cursor at the current step. gymnax's own visualizer is not used: its classic-control frames
  need gymnasium's pygame renderer (not a dependency here) and it draws only the envs it knows.

Every frame carries a one-line header (the caller's title, the step and the return so far).
A family is matched by its env's module, so a plug-in family on our CartPole env is drawn as
CartPole.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import subprocess
import sys
import warnings
from typing import Any, Callable

import numpy as np
from PIL import Image, ImageDraw, ImageFont

WIDTH, HEIGHT = 480, 320
HEADER = 18  # px of the header strip at the top
BG = (250, 250, 250)
INK = (30, 30, 30)
GOAL = (40, 160, 60)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode on the host (numpy leaves), what a drawer reads.

    Attributes:
      env: the family's env (its class picks the drawer; Swimmer's carries its MjModel).
      params: the task's EnvParams.
      states: the env-state pytree, leaves [n, ...]: the reset state, then the state after
        each step while the episode ran (its last step included).
      obs: f32[n, o] the observation of each of those states.
      returns: f32[n] return so far (0 at the reset state).
      title: header text (family, seed, task).
    """

    env: Any
    params: Any
    states: Any
    obs: np.ndarray
    returns: np.ndarray
    title: str

    @property
    def n(self) -> int:
        return int(self.obs.shape[0])

    def state(self, i: int) -> Any:
        """The env state of frame i (leaves without the leading axis)."""
        import jax

        return jax.tree.map(lambda x: x[i], self.states)


@dataclasses.dataclass(frozen=True)
class Drawing:
    """frames: uint8[n, HEIGHT, WIDTH, 3]; how: how they were drawn (one line); fps: the env's
    real-time frame rate (1 / its step's duration)."""

    frames: np.ndarray
    how: str
    fps: float


def _font():
    try:
        return ImageFont.load_default(size=12)
    except TypeError:  # Pillow < 10.1: the bitmap font has one size
        return ImageFont.load_default()


def _header(img: Image.Image, ep: Episode, i: int) -> Image.Image:
    """Writes the title, the step and the return so far into the top strip."""
    d = ImageDraw.Draw(img)
    d.rectangle([0, 0, WIDTH, HEADER], fill=(235, 235, 235))
    font = _font()
    # The step and the return right-aligned; a title too long for the rest is cut.
    right = f"step {i}/{ep.n - 1}  return {ep.returns[i]:.4g}"
    w = d.textlength(right, font=font)
    title = ep.title
    while title and d.textlength(title, font=font) > WIDTH - w - 16:
        title = title[:-2] + "~"
    d.text((4, 2), title, fill=INK, font=font)
    d.text((WIDTH - w - 4, 2), right, fill=INK, font=font)
    return img


def _canvas() -> tuple[Image.Image, ImageDraw.ImageDraw]:
    img = Image.new("RGB", (WIDTH, HEIGHT), BG)
    return img, ImageDraw.Draw(img)


# --- CartPole ------------------------------------------------------------------------------------


def cartpole_frame(x: float, theta: float, x_goal: float | None, x_threshold: float,
                   length: float) -> Image.Image:
    """One CartPole picture: gymnasium's layout (the world 2 x_threshold wide across the frame,
    the pole 2 length long), the goal as a vertical green line when given."""
    img, d = _canvas()
    scale = WIDTH / (2 * x_threshold * 1.1)
    cx = lambda v: WIDTH / 2 + v * scale  # noqa: E731 - world x -> px
    track_y = HEADER + 0.7 * (HEIGHT - HEADER)
    d.line([0, track_y, WIDTH, track_y], fill=INK, width=1)
    for edge in (-x_threshold, x_threshold):  # where the episode terminates
        d.line([cx(edge), track_y - 8, cx(edge), track_y + 8], fill=(200, 60, 60), width=2)
    if x_goal is not None:
        gx = min(max(cx(x_goal), 0), WIDTH - 1)
        d.line([gx, HEADER, gx, HEIGHT], fill=GOAL, width=2)
    cart_w, cart_h = 50 * WIDTH / 600, 30 * WIDTH / 600
    px = cx(x)
    d.rectangle([px - cart_w / 2, track_y - cart_h / 2, px + cart_w / 2, track_y + cart_h / 2],
                fill=INK)
    pole = 2 * length * scale
    axle = (px, track_y - cart_h / 4)
    # The pole as a rotated rectangle (PIL's wide lines step visibly at small angles).
    along = np.array([np.sin(theta), -np.cos(theta)])
    across = np.array([-along[1], along[0]]) * 5 * WIDTH / 600
    base = np.array(axle)
    d.polygon([tuple(base - across), tuple(base + across), tuple(base + across + pole * along),
               tuple(base - across + pole * along)], fill=(202, 152, 101))
    r = 5 * WIDTH / 600
    d.ellipse([axle[0] - r, axle[1] - r, axle[0] + r, axle[1] + r], fill=(129, 132, 203))
    return img


def draw_cartpole(ep: Episode) -> Drawing:
    p = ep.params
    goal = float(p.x_goal) if ep.env.name == "CartPole-Goal" else None
    frames = []
    for i in range(ep.n):
        s = ep.state(i)
        img = cartpole_frame(float(s.x), float(s.theta), goal, float(p.x_threshold),
                             float(p.length))
        frames.append(np.asarray(_header(img, ep, i)))
    return Drawing(np.stack(frames), "2-D drawing of cart, pole and goal (PIL)",
                   1.0 / float(p.tau))


# --- LunarLander ---------------------------------------------------------------------------------


def draw_lunarlander(ep: Episode) -> Drawing:
    import jax

    from envs import lunarlander as ll

    px_per_m = WIDTH / ll.W  # the viewport is W x H metres (gymnasium's 600 x 400 px at 30 px/m)

    def to_px(pts):
        pts = np.asarray(pts, np.float64)
        return [(float(a) * px_per_m, HEIGHT - float(b) * px_per_m) for a, b in pts]

    xs = ll.chunk_x()
    polys = jax.jit(jax.vmap(ll.body_polygons))(ep.states)
    hulls, legs = map(np.asarray, polys)
    x1, x2 = xs[ll.CHUNKS // 2 - 1], xs[ll.CHUNKS // 2 + 1]  # gymnasium's helipad_x1, _x2
    goal_x = ll.W / 2 + float(ep.params.x_goal) * ll.W / 2  # obs x = (x - W/2) / (W/2)
    show_goal = int(ep.params.reward_mode) != 0
    frames = []
    for i in range(ep.n):
        img = Image.new("RGB", (WIDTH, HEIGHT), (20, 22, 40))
        d = ImageDraw.Draw(img)
        ground = to_px(np.stack([xs, np.asarray(ep.states.terrain_y[i])], -1))
        d.polygon(ground + [(WIDTH, HEIGHT), (0, HEIGHT)], fill=(205, 205, 205))
        for fx, colour in [(x1, (204, 204, 0)), (x2, (204, 204, 0))] + (
                [(goal_x, GOAL)] if show_goal else []):
            (bx, by), (tx, ty) = to_px([(fx, ll.HELIPAD_Y), (fx, ll.HELIPAD_Y + 50 / ll.SCALE)])
            d.line([bx, by, tx, ty], fill=(240, 240, 240), width=1)
            d.polygon([(tx, ty), (tx, ty + 10 * px_per_m / ll.SCALE),
                       (tx + 25 * px_per_m / ll.SCALE, ty + 5 * px_per_m / ll.SCALE)],
                      fill=colour)
        for leg in legs[i]:
            d.polygon(to_px(leg), fill=(153, 128, 230), outline=(77, 77, 128))
        d.polygon(to_px(hulls[i]), fill=(128, 102, 230), outline=(77, 77, 128))
        frames.append(np.asarray(_header(img, ep, i)))
    return Drawing(np.stack(frames), "2-D drawing of terrain, helipad, goal flag and lander "
                                     "(PIL)", float(ll.FPS))


# --- Swimmer -------------------------------------------------------------------------------------


# A renderer probe run in a child process: creating a GL context where none can be made may
# abort the process (a C-level abort, not an exception), which must never take a run or a
# test session down with it.
_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
          "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); r.render(); r.close()")


@functools.lru_cache(maxsize=None)
def _gl_usable() -> tuple:
    """(ok, why): whether MuJoCo's offscreen renderer can be used in this process: its GL
    backend (fixed when mujoco was imported, from MUJOCO_GL) is a headless one (egl, osmesa)
    or has a display, and a child process with the same backend made a context and rendered."""
    import mujoco.rendering.classic.gl_context as gl

    backend = getattr(gl, "_MUJOCO_GL", "")
    if backend in ("disable", "disabled", "off", "false", "0"):
        return False, f"MUJOCO_GL={backend}"
    if backend not in ("egl", "osmesa") and not os.environ.get("DISPLAY"):
        return False, (f"mujoco was imported with GL backend {backend or 'glfw'!r} and there is "
                       "no display (set MUJOCO_GL=egl before anything imports mujoco)")
    env = dict(os.environ, MUJOCO_GL=backend) if backend else dict(os.environ)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                           text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"the GL probe failed: {type(e).__name__}"
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [f"exit status {r.returncode}"])[-1]
        return False, f"no OpenGL context ({last[:100]})"
    return True, ""


def _swimmer_mujoco(ep: Episode, ghost_x: np.ndarray) -> np.ndarray:
    """MuJoCo's offscreen renderer through the model's tracking camera; raises where no
    OpenGL context can be made (`_gl_usable`)."""
    import mujoco

    ok, why = _gl_usable()
    if not ok:
        raise RuntimeError(why)
    m = ep.env.mj_model
    d = mujoco.MjData(m)
    with warnings.catch_warnings():  # GLFW warns before it fails where there is no display
        warnings.simplefilter("ignore")
        renderer = mujoco.Renderer(m, HEIGHT, WIDTH)
    try:
        frames = []
        for i in range(ep.n):
            d.qpos[:] = ep.states.qpos[i]
            d.qvel[:] = ep.states.qvel[i]
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera="track")
            scn = renderer.scene
            if scn.ngeom < scn.maxgeom:  # the v_goal marker: a green sphere beside the path
                mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                                    np.array([0.08, 0, 0]), np.array([ghost_x[i], 0.6, 0.0]),
                                    np.eye(3).ravel(), np.array([0.16, 0.63, 0.24, 1.0]))
                scn.ngeom += 1
            img = Image.fromarray(renderer.render())
            frames.append(np.asarray(_header(img, ep, i)))
        return np.stack(frames)
    finally:
        renderer.close()


def _swimmer_projection(ep: Episode, ghost_x: np.ndarray) -> np.ndarray:
    """Top-down (x, y) projection of the capsules from `mj_forward`, centred on the torso's
    centre of mass like the tracking camera; a 0.5 m grid shows the motion."""
    import mujoco

    m = ep.env.mj_model
    d = mujoco.MjData(m)
    caps = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    scale = WIDTH / 6.0  # 6 m across
    frames = []
    for i in range(ep.n):
        d.qpos[:] = ep.states.qpos[i]
        d.qvel[:] = ep.states.qvel[i]
        mujoco.mj_forward(m, d)
        centre = d.subtree_com[1][:2].copy()
        img, draw = _canvas()

        def to_px(p):
            return (WIDTH / 2 + (p[0] - centre[0]) * scale,
                    (HEADER + HEIGHT) / 2 - (p[1] - centre[1]) * scale)

        for gx in np.arange(np.floor((centre[0] - 3) * 2) / 2, centre[0] + 3, 0.5):
            x = to_px((gx, 0))[0]
            draw.line([x, HEADER, x, HEIGHT], fill=(220, 220, 220), width=1)
        g = to_px((ghost_x[i], 0.6))[0]
        draw.line([g, HEADER, g, HEIGHT], fill=GOAL, width=2)
        for c in caps:
            half, radius = m.geom_size[c][1], m.geom_size[c][0]
            axis = d.geom_xmat[c].reshape(3, 3)[:, 2]
            a, b = d.geom_xpos[c] + half * axis, d.geom_xpos[c] - half * axis
            w = max(2, int(2 * radius * scale))
            pa, pb = to_px(a), to_px(b)
            draw.line([pa, pb], fill=(204, 153, 102), width=w)
            for q in (pa, pb):
                draw.ellipse([q[0] - w / 2, q[1] - w / 2, q[0] + w / 2, q[1] + w / 2],
                             fill=(204, 153, 102))
        frames.append(np.asarray(_header(img, ep, i)))
    return np.stack(frames)


def draw_swimmer(ep: Episode) -> Drawing:
    from envs import swimmer as sw

    t = np.arange(ep.n) * sw.DT
    ghost_x = float(ep.states.qpos[0][0]) + float(ep.params.v_goal) * t
    fps = 1.0 / sw.DT
    try:
        frames = _swimmer_mujoco(ep, ghost_x)
        return Drawing(frames, "MuJoCo's offscreen renderer (tracking camera); green sphere: a "
                               "body moving at v_goal", fps)
    except Exception as e:  # noqa: BLE001 - no OpenGL context here: fall back to 2-D
        why = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        frames = _swimmer_projection(ep, ghost_x)
        return Drawing(frames, f"2-D top-down projection of the bodies (MuJoCo's renderer "
                               f"unavailable: {why}); green line: a body moving at v_goal", fps)


# --- any family: the observation over time -------------------------------------------------------

LINES_UP_TO = 12
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
            (0, 0, 128), (128, 0, 0)]


def draw_observations(ep: Episode) -> Drawing:
    """The observation so far: a line per coordinate (scaled by its largest |value|), or a
    heat map (coordinate x step) past `LINES_UP_TO` coordinates; a cursor at the current step."""
    obs = np.asarray(ep.obs, np.float64).reshape(ep.n, -1)
    scale = np.max(np.abs(obs), axis=0)
    norm = obs / np.where(scale > 0, scale, 1.0)  # in [-1, 1]
    left, right, top, bottom = 30, WIDTH - 10, HEADER + 10, HEIGHT - 20
    span = max(ep.n - 1, 1)
    col = lambda t: left + (right - left) * t / span  # noqa: E731 - step -> px
    row = lambda v: top + (bottom - top) * (1 - v) / 2  # noqa: E731 - [-1, 1] -> px
    heat = None
    if obs.shape[1] > LINES_UP_TO:
        rgb = np.stack([np.clip(255 * (norm > 0) * norm, 0, 255), np.zeros_like(norm),
                        np.clip(-255 * (norm < 0) * norm, 0, 255)], -1).astype(np.uint8)
        heat = Image.fromarray(rgb.transpose(1, 0, 2)).resize(
            (right - left, bottom - top), Image.NEAREST)
    frames = []
    for i in range(ep.n):
        img, d = _canvas()
        d.rectangle([left, top, right, bottom], outline=INK)
        if heat is not None:
            img.paste(heat, (left, top))
        else:
            d.line([left, row(0), right, row(0)], fill=(210, 210, 210))
            for k in range(obs.shape[1]):  # legend: obs[k] in its line's colour
                d.text((left + 4 + 36 * k, top + 2), f"o[{k}]", font=_font(),
                       fill=_PALETTE[k % len(_PALETTE)])
            for k in range(obs.shape[1]):
                pts = [(col(t), row(norm[t, k])) for t in range(i + 1)]
                colour = _PALETTE[k % len(_PALETTE)]
                if len(pts) > 1:
                    d.line(pts, fill=colour, width=2)
                d.ellipse([pts[-1][0] - 2, pts[-1][1] - 2, pts[-1][0] + 2, pts[-1][1] + 2],
                          fill=colour)
        d.line([col(i), top, col(i), bottom], fill=(200, 60, 60), width=1)
        d.text((left, bottom + 3), f"observation ({obs.shape[1]} coordinates, each / its max "
                                   f"|value|) against step", fill=INK, font=_font())
        frames.append(np.asarray(_header(img, ep, i)))
    how = ("observation heat map (coordinate x step; red +, blue -)" if heat is not None
           else "line plot of the observation's coordinates over time")
    return Drawing(np.stack(frames), f"{how}: no picture of this env (PIL)", 20.0)


DRAWERS: dict[str, Callable[[Episode], Drawing]] = {
    "envs.cartpole": draw_cartpole,
    "envs.lunarlander": draw_lunarlander,
    "envs.swimmer": draw_swimmer,
}


def draw(ep: Episode) -> Drawing:
    """The frames of `ep`, by its env's module (`DRAWERS`); the observation plot otherwise."""
    return DRAWERS.get(type(ep.env).__module__, draw_observations)(ep)
