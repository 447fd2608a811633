"""Writes tests/data/lunarlander_reference.npz: reference traces from gymnasium's Box2D LunarLander-v3.

Needs Box2D (`pip install box2d`); CI does not: the tests read only the committed npz.
Paired seeds: gymnasium's reset draws, from `np_random` seeded by `seed`, 12 terrain heights
uniform(0, H/2), then the initial force (F_x, F_y) uniform(-1000, 1000); every step (the reset's
own step included) then draws two dispersion values uniform(-1, 1). We replay that generator
(`gymnasium.utils.seeding.np_random(seed)`) to record the exact draws, and check its state
against the env's after every step. `np_random(seed)` is numpy's `default_rng(seed)`, so the draws
of a seed can be regenerated without Box2D (tests/envs/test_lunarlander.py does, for hs_*).

Contents (arrays, prefixes):
  ff_*   free fall, no engines: seeds, heights[S, 12], force[S, 2], obs[S, 31, 8] (reset obs + 30
         steps), leg_angle[S, 2] (joint angles after reset), pos0[S, 2] (hull origin after reset).
  rp_*   replay until first contact (a leg or the hull touches, or termination): seeds, heights,
         force, actions[S, T] (-1 padded), disp[S, T, 2] (the step's dispersion draws, SCALE
         not applied), obs[S, T+1, 8], length[S] (steps recorded). Half the seeds replay the
         heuristic's actions, half a random policy (p = 0.25 each action, main engine held).
  hs_*   gymnasium's heuristic on 50 seeds, max 1000 steps: seeds, heights, force, ret, length,
         slept (ended by "not awake"), crashed (ended by game over or |x| >= 1).

Run: python scripts/make_lunar_reference.py
"""

from __future__ import annotations

import importlib.util
import os

import gymnasium
import numpy as np
from gymnasium.utils import seeding

H = 400 / 30.0


def _load_module():
    # Loaded by path: gymnasium.envs.box2d's __init__ also imports CarRacing (needs pygame).
    path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "box2d", "lunar_lander.py")
    spec = importlib.util.spec_from_file_location("_gym_lunar_lander", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


LL = _load_module()


class Paired:
    """A Box2D LunarLander and a copy of its generator, so every draw is recorded."""

    def __init__(self):
        self.env = LL.LunarLander()

    def reset(self, seed):
        self.rng, _ = seeding.np_random(seed)
        heights = self.rng.uniform(0, H / 2, size=(12,))
        force = np.array([self.rng.uniform(-1000, 1000), self.rng.uniform(-1000, 1000)])
        self.rng.uniform(-1, 1), self.rng.uniform(-1, 1)  # the reset's own step
        obs, _ = self.env.reset(seed=seed)
        self._check()
        return obs, heights, force

    def step(self, a):
        disp = np.array([self.rng.uniform(-1, 1), self.rng.uniform(-1, 1)])
        out = self.env.step(a)
        self._check()
        return out, disp

    def _check(self):
        assert self.rng.bit_generator.state == self.env.np_random.bit_generator.state

    def touching(self):
        e = self.env
        return bool(e.legs[0].ground_contact or e.legs[1].ground_contact or e.game_over)


def free_fall(p, seeds, steps=30):
    out = {k: [] for k in ("heights", "force", "obs", "leg_angle", "pos0")}
    for s in seeds:
        obs, h, f = p.reset(int(s))
        e = p.env
        out["leg_angle"].append([e.legs[0].joint.angle, e.legs[1].joint.angle])
        out["pos0"].append([e.lander.position.x, e.lander.position.y])
        seq = [obs]
        for _ in range(steps):
            (obs, r, term, trunc, _), _ = p.step(0)
            assert not term
            seq.append(obs)
        out["heights"].append(h)
        out["force"].append(f)
        out["obs"].append(seq)
    return {"ff_" + k: np.asarray(v, np.float64) for k, v in out.items()} | {
        "ff_seeds": np.asarray(seeds)
    }


def replay(p, seeds, max_steps=600):
    out = {k: [] for k in ("heights", "force", "actions", "disp", "obs", "length")}
    for j, s in enumerate(seeds):
        obs, h, f = p.reset(int(s))
        act_rng = np.random.default_rng(1000 + int(s))
        heuristic = j % 2 == 0
        acts, disps, seq = [], [], [obs]
        a = 0
        for t in range(max_steps):
            if heuristic:
                a = int(LL.heuristic(p.env, obs))
            elif t % 4 == 0:
                a = int(act_rng.integers(0, 4))
            (obs, r, term, trunc, _), d = p.step(a)
            acts.append(a)
            disps.append(d)
            seq.append(obs)
            if term or p.touching():
                break
        n = len(acts)
        pad = max_steps - n
        out["actions"].append(np.array(acts + [-1] * pad))
        out["disp"].append(np.concatenate([np.array(disps), np.zeros((pad, 2))]))
        out["obs"].append(np.concatenate([np.array(seq), np.zeros((pad, 8))]))
        out["length"].append(n)
        out["heights"].append(h)
        out["force"].append(f)
    T = int(max(out["length"]))
    res = {
        "rp_seeds": np.asarray(seeds),
        "rp_heights": np.asarray(out["heights"]),
        "rp_force": np.asarray(out["force"]),
        "rp_actions": np.asarray(out["actions"])[:, :T].astype(np.int8),
        "rp_disp": np.asarray(out["disp"])[:, :T],
        "rp_obs": np.asarray(out["obs"])[:, : T + 1],
        "rp_length": np.asarray(out["length"]),
    }
    return res


def heuristic_outcomes(p, seeds, max_steps=1000):
    out = {k: [] for k in ("heights", "force", "ret", "length", "slept", "crashed")}
    for s in seeds:
        obs, h, f = p.reset(int(s))
        ret, n, slept, crashed = 0.0, 0, False, False
        for t in range(max_steps):
            (obs, r, term, trunc, _), _ = p.step(int(LL.heuristic(p.env, obs)))
            ret += r
            n += 1
            if term:
                slept = not p.env.lander.awake
                crashed = not slept
                break
        for k, v in zip(out, (h, f, ret, n, slept, crashed)):
            out[k].append(v)
    return {"hs_" + k: np.asarray(v) for k, v in out.items()} | {"hs_seeds": np.asarray(seeds)}


def main():
    p = Paired()
    data = {}
    data |= free_fall(p, np.arange(20))
    data |= replay(p, np.arange(100, 112))
    data |= heuristic_outcomes(p, np.arange(50))
    for k, v in data.items():
        if v.dtype == np.float64:
            data[k] = v.astype(np.float32) if k.endswith("obs") else v
    path = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "lunarlander_reference.npz")
    np.savez_compressed(path, **data)
    print("wrote", os.path.normpath(path), os.path.getsize(path), "bytes")
    print("replay lengths", data["rp_length"])
    hs = data
    print(
        f"heuristic: return {hs['hs_ret'].mean():.1f} +- {hs['hs_ret'].std():.1f}, slept "
        f"{hs['hs_slept'].mean():.2f}, crashed {hs['hs_crashed'].mean():.2f}, "
        f"mean length {hs['hs_length'].mean():.0f}"
    )


if __name__ == "__main__":
    main()
