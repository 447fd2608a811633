"""The meta-RL locomotion families of MAML, ProMP and PEARL on gymnasium's v5 physics:
HalfCheetah-Vel, HalfCheetah-Dir, Ant-Dir and Ant-Goal (docs/LOCOMOTION.md gives the sources).

Each is a `brax/<name>` family (`envs.brax_family`) with `physics: gymnasium` and its task and
reward fixed here (the factory's arguments are the settings the literature varies):

    halfcheetah-vel  velocity ~ U[v_min, v_max] = U[0, 2]   -|v_x - velocity| - 0.05 |a|^2
    halfcheetah-dir  direction in {-1, +1}                  direction v_x - 0.05 |a|^2
    ant-dir          angle ~ U[0, 2 pi) ({0, pi} with       (cos, sin) . (v_x, v_y) - 0.5 |a|^2
                     forward_backward)                      - 5e-4 contact + 1 healthy;
                                                            ends when z leaves [0.2, 1]
    ant-goal         goal ~ U(disk of radius 3)             -||(x, y) - goal||_1 - 0.1 |a|^2
                                                            - 5e-4 contact

Horizon 200. HalfCheetah's velocity reads qpos[0] (gymnasium's HalfCheetah-v5), Ant's the
torso's xpos after the step (Ant-v5; its contact cost is Ant-v5's, on cfrc_ext clipped to
[-1, 1]). Observations: HalfCheetah qpos[1:] then qvel (17), Ant qpos[2:] then qvel (27, no
contact forces); Ant-Goal observes its own (x, y) as well (29, as ProMP's and PEARL's do: a goal
cannot be reached blind), `observe_xy=False` gives the 27. The task is never observed.

Per-step reward ranges (the cost clips each step's reward into them; exact but for speed and
distance): `max_speed` bounds |v| (3 m/s, above the speeds random and full-amplitude actions
reach: docs/LOCOMOTION.md), `max_distance` the distance to the goal (the farthest goal's
distance from the origin, 3 sqrt(2) in L1, plus 4 m).
"""

from __future__ import annotations

import math

from envs.brax_family import make_family
from envs.family import TaskFamily, check_choice, check_number, check_order

MAX_SPEED = 3.0
DISTANCE_MARGIN = 4.0  # m beyond the farthest goal's distance from the origin
INTEGRATORS = ("rk4", "euler")
BACKENDS = ("mjx", "mujoco")


def _common(fam: str, backend: str, integrator: str) -> None:
    check_choice(fam, "backend", backend, BACKENDS)
    check_choice(fam, "integrator", integrator, INTEGRATORS)


def halfcheetah_vel(max_steps: int = 200, v_min: float = 0.0, v_max: float = 2.0,
                    backend: str = "mjx", integrator: str = "euler") -> TaskFamily:
    """HalfCheetah-Vel (MAML's ranges): velocity ~ U(v_min, v_max); `integrator` "euler"
    (HalfCheetah-v5's) or "rk4"; `backend` "mjx" or "mujoco"."""
    fam = "halfcheetah-vel"
    v_min = check_number(fam, "v_min", v_min)
    v_max = check_number(fam, "v_max", v_max)
    check_order(fam, "v_min", v_min, "v_max", v_max)
    _common(fam, backend, integrator)
    return make_family(
        "halfcheetah", max_steps, name=fam, backend=backend, physics="gymnasium",
        integrator=integrator, exclude_current_positions=True,
        task={"velocity": {"uniform": [v_min, v_max]}},
        reward={"kind": "target_velocity", "ctrl_cost": 0.05, "position": "qpos",
                "max_speed": MAX_SPEED},
        reward_range=None,
        record={"v_min": v_min, "v_max": v_max, "backend": backend, "integrator": integrator})


def halfcheetah_dir(max_steps: int = 200, backend: str = "mjx",
                    integrator: str = "euler") -> TaskFamily:
    """HalfCheetah-Dir (MAML, PEARL): direction -1 or +1 with equal odds."""
    fam = "halfcheetah-dir"
    _common(fam, backend, integrator)
    return make_family(
        "halfcheetah", max_steps, name=fam, backend=backend, physics="gymnasium",
        integrator=integrator, exclude_current_positions=True,
        task={"direction": {"choice": [-1.0, 1.0]}},
        reward={"kind": "direction", "ctrl_cost": 0.05, "position": "qpos",
                "max_speed": MAX_SPEED},
        reward_range=None, record={"backend": backend, "integrator": integrator})


def ant_dir(max_steps: int = 200, forward_backward: bool = False,
            terminate_when_unhealthy: bool = True, backend: str = "mjx",
            integrator: str = "rk4") -> TaskFamily:
    """Ant-Dir: the direction's angle ~ U[0, 2 pi) (ProMP's and PEARL's 2-D task), or 0 / pi
    with equal odds with `forward_backward` (MAML's and PEARL's ant-fwd-back); reward and
    termination of Ant-v5 (PEARL's ant-dir: the same weights); `integrator` "rk4" (Ant-v5's)
    or "euler" (faster, not gymnasium's physics)."""
    fam = "ant-dir"
    if not isinstance(forward_backward, bool):
        raise ValueError(f"env {fam!r}: forward_backward={forward_backward!r} is invalid: "
                         f"allowed true or false")
    if not isinstance(terminate_when_unhealthy, bool):
        raise ValueError(f"env {fam!r}: terminate_when_unhealthy={terminate_when_unhealthy!r} "
                         f"is invalid: allowed true or false")
    _common(fam, backend, integrator)
    angle = ({"choice": [0.0, math.pi]} if forward_backward
             else {"uniform": [0.0, 2.0 * math.pi]})
    return make_family(
        "ant", max_steps, name=fam, backend=backend, physics="gymnasium",
        integrator=integrator, exclude_current_positions=True, task={"angle": angle},
        reward={"kind": "direction", "ctrl_cost": 0.5, "contact_cost": 5e-4, "survive": 1.0,
                "healthy_z": [0.2, 1.0], "terminate_when_unhealthy": terminate_when_unhealthy,
                "position": "xpos", "max_speed": MAX_SPEED},
        reward_range=None,
        record={"forward_backward": forward_backward,
                "terminate_when_unhealthy": terminate_when_unhealthy, "backend": backend,
                "integrator": integrator})


def ant_goal(max_steps: int = 200, radius: float = 3.0, norm: str = "l1",
             observe_xy: bool = True, backend: str = "mjx",
             integrator: str = "rk4") -> TaskFamily:
    """Ant-Goal (ProMP, PEARL): goal uniform in the disk of `radius`; reward minus its `norm`
    ("l1", the sources' code, or "l2") distance to the goal, PEARL's control (0.1) and Ant-v5's
    contact costs, no survive bonus, no termination."""
    fam = "ant-goal"
    radius = check_number(fam, "radius", radius, minimum=0.0)
    check_choice(fam, "norm", norm, ("l1", "l2"))
    if not isinstance(observe_xy, bool):
        raise ValueError(f"env {fam!r}: observe_xy={observe_xy!r} is invalid: allowed true or "
                         f"false")
    _common(fam, backend, integrator)
    return make_family(
        "ant", max_steps, name=fam, backend=backend, physics="gymnasium",
        integrator=integrator, exclude_current_positions=not observe_xy,
        task={"goal": {"disk": radius}},
        reward={"kind": "goal", "norm": norm, "ctrl_cost": 0.1, "contact_cost": 5e-4,
                "position": "xpos",
                "max_distance": radius * (math.sqrt(2.0) if norm == "l1" else 1.0)
                + DISTANCE_MARGIN},
        reward_range=None,
        record={"radius": radius, "norm": norm, "observe_xy": observe_xy, "backend": backend,
                "integrator": integrator})
