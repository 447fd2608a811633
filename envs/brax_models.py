"""The physics of brax's environments as MuJoCo models: as brax simulates them
(`brax_physics`, through `brax.envs.get_environment`), or brax's model file edited into
gymnasium's v5 environment (`gymnasium_physics`), read from the installed brax package at run
time (never copied).

A `Physics` is what `envs.mujoco_env.MuJoCoTaskEnv` needs: the model (its options are the
physics), the substeps per env step, the observation's excluded leading qpos and the reset
noise. `LAYOUTS` lists the brax environments whose observation (qpos[exclude:] then qvel) and
reset (qpos0 + U(-s, s), s N(0, 1)) the env reproduces; a brax environment with another
observation (hopper's and walker2d's clipped velocities, humanoid's inertias) is refused.

Gymnasium's v5 edits (`GYMNASIUM`), each checked by a test that compares every numeric
`MjModel` field with gymnasium's own model (names, colours and brax's `<custom>` numerics aside):
- HalfCheetah-v5: every geom collides (contype 1; brax's file gives contype 1 to the head and
  the thighs and feet only, so its torso and shins pass through the floor), solver iterations
  100 (brax: 4). Euler, timestep 0.01, 5 substeps: dt 0.05.
- Ant-v5: brax's four massless foot spheres removed (brax's only colliding geoms), every other
  geom collides with margin 0.01 as in gymnasium's file, RK4 (brax: Euler), solver iterations
  100 (brax: 4). Timestep 0.01, 5 substeps: dt 0.05.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import os

import mujoco

INTEGRATORS = {"rk4": mujoco.mjtIntegrator.mjINT_RK4, "euler": mujoco.mjtIntegrator.mjINT_EULER}


@dataclasses.dataclass(frozen=True)
class Layout:
    """A brax environment's model file, observation and reset, as this package reproduces
    them: `file` in brax's assets; qpos[exclude:] then qvel observed; reset noise scale."""

    file: str
    exclude: int
    reset_noise_scale: float = 0.1


LAYOUTS = {
    "ant": Layout("ant.xml", exclude=2),
    "halfcheetah": Layout("half_cheetah.xml", exclude=1),
}
# brax name -> the gymnasium v5 environment whose physics `gymnasium_physics` gives.
GYMNASIUM = {"halfcheetah": "HalfCheetah-v5", "ant": "Ant-v5"}
FRAME_SKIP_V5 = 5
# mjx Option fields copied onto the C model so both backends simulate brax's settings.
_OPTION_FIELDS = ("timestep", "iterations", "ls_iterations", "tolerance", "ls_tolerance",
                  "impratio", "integrator", "solver", "cone", "jacobian", "disableflags")


@dataclasses.dataclass(frozen=True, eq=False)
class Physics:
    """A MuJoCo model with its env step: `frame_skip` substeps; qpos[exclude:] observed;
    reset noise scale; `source` says where it came from ("brax" or the gymnasium id)."""

    model: mujoco.MjModel
    frame_skip: int
    exclude: int
    reset_noise_scale: float
    source: str


def asset_path(file: str) -> str:
    """Path of `file` in the installed brax package's `envs/assets` (brax is not imported)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("brax families need the brax package for its model files "
                          "(pip install brax)")
    path = os.path.join(list(spec.submodule_search_locations)[0], "envs", "assets", file)
    if not os.path.exists(path):
        raise FileNotFoundError(f"brax's model file is missing: {path}")
    return path


def brax_physics(name: str) -> Physics:
    """brax's `name` as brax simulates it on its "mjx" backend: the model brax loads
    (`env.sys.mj_model`: brax's loader fuses bodies that have no joint into their parents, so
    its bodies and geoms are fewer and in another order than the file's) with the solver
    options brax sets for MJX (`env.sys.opt`: brax's ant
    takes 1 Newton iteration and 4 line-search steps, no Euler damping), brax's substeps."""
    import warnings

    import brax.envs

    layout = LAYOUTS[name]
    with warnings.catch_warnings():  # brax warns that its own pipelines are unmaintained
        warnings.simplefilter("ignore")
        env = brax.envs.get_environment(name, backend="mjx")
    m = copy.deepcopy(env.sys.mj_model)  # brax's own load: bodies without joints fused
    for field in _OPTION_FIELDS:
        v = getattr(env.sys.opt, field)
        setattr(m.opt, field, type(getattr(m.opt, field))(v))
    noise = float(getattr(env, "_reset_noise_scale", layout.reset_noise_scale))
    return Physics(model=m, frame_skip=int(env._n_frames), exclude=layout.exclude,
                   reset_noise_scale=noise, source="brax")


def gymnasium_spec(name: str) -> mujoco.MjSpec:
    """brax's model file of `name` edited into gymnasium's v5 model (see the module doc)."""
    spec = mujoco.MjSpec.from_file(asset_path(LAYOUTS[name].file))
    if name == "ant":
        for geom in list(spec.geoms):
            if geom.name.endswith("_foot_geom"):
                spec.delete(geom)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    for geom in spec.geoms:
        geom.contype = 1
        if name == "ant":
            geom.margin = 0.01
    spec.option.iterations = 100
    return spec


def gymnasium_physics(name: str, integrator: str | None = None) -> Physics:
    """`name` with gymnasium's v5 physics (`GYMNASIUM[name]`), 5 substeps of 0.01 s;
    `integrator` "rk4" or "euler" replaces the v5 model's (None keeps it)."""
    import warnings

    with warnings.catch_warnings():  # the model file's settotalmass is deprecated in MuJoCo
        warnings.simplefilter("ignore")
        m = gymnasium_spec(name).compile()
    if integrator is not None:
        m.opt.integrator = INTEGRATORS[integrator]
    return Physics(model=m, frame_skip=FRAME_SKIP_V5, exclude=LAYOUTS[name].exclude,
                   reset_noise_scale=LAYOUTS[name].reset_noise_scale, source=GYMNASIUM[name])
