"""Sweeps equal their separate runs; sharded seeds equal the one-device run."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config
from pblrl_jax.runs.sweep import grid_points, parse_grid, run_sweep
from conftest import TINY_CONFIG  # noqa: E402

TINY = TINY_CONFIG


def test_2x2_sweep_equals_separate_runs():
    grid = {"N": [1, 3], "beta": [0.01, 0.05]}
    sw = run_sweep(TINY, grid, n_seeds=2, n_tasks=6, chunk_size=3)
    assert sw.metrics["cost"].shape == (4, 2, 6)
    from pblrl_jax.core.loop import make_train
    for i, p in enumerate(sw.points):
        c = TINY.replace(**p)
        single = experiment.run(c, n_seeds=2, n_tasks=6)
        for k, v in single.metrics.items():
            np.testing.assert_allclose(sw.metrics[k][i], v, rtol=1e-5, atol=1e-6, err_msg=f"{p} {k}")
    # N really differs between points: meta updates every task vs every third task.
    assert sw.metrics["is_meta"][0, 0].all() and sw.metrics["is_meta"][2, 0].sum() == 2


def test_parse_grid_errors():
    assert parse_grid(["N=25,50", "lam=0.1"]) == {"N": [25, 50], "lam": [0.1]}
    with pytest.raises(ValueError, match="cannot be swept"):
        parse_grid(["horizon=10,20"])
    with pytest.raises(ValueError, match="'x' is not a number"):
        parse_grid(["beta=0.1,x"])
    with pytest.raises(ValueError, match="delta=2.0 is invalid"):
        run_sweep(TINY, {"delta": [0.1, 2.0]}, n_seeds=1, n_tasks=1)


def test_grid_points_of_a_mapping_and_of_a_list():
    assert grid_points(TINY, {"N": [1, 3], "beta": [0.1]}) == [{"N": 1, "beta": 0.1},
                                                              {"N": 3, "beta": 0.1}]
    design = [{"alpha": 0.01, "beta": 0.1}, {"alpha": 0.001, "beta": 0.01}]
    assert grid_points(TINY, design) == design  # as given, not crossed
    with pytest.raises(ValueError, match="'horizon' cannot be swept"):
        grid_points(TINY, [{"horizon": 10}])
    with pytest.raises(ValueError, match="beta=-1"):
        grid_points(TINY, [{"beta": 0.1}, {"beta": -1}])


_SHARD_SCRIPT = r"""
import json, sys, jax, numpy as np
from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config
c = Config(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=2, init_std=0.1)
res = experiment.run(c, n_seeds=4, n_tasks=4)
shards = len(res.state.task_index.sharding.device_set)
np.savez(sys.argv[1], **res.metrics)
print(json.dumps({"devices": jax.device_count(), "shards": shards}))
"""


def test_sharded_run_equals_one_device(tmp_path):
    outs = {}
    for n in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}",
                   JAX_PLATFORMS="cpu")
        path = tmp_path / f"m{n}.npz"
        r = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT, str(path)], env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        info = json.loads(r.stdout.strip().splitlines()[-1])
        assert info["devices"] == n and info["shards"] == n
        outs[n] = dict(np.load(path))
    for k in outs[1]:
        np.testing.assert_allclose(outs[2][k], outs[1][k], rtol=1e-5, atol=1e-6, err_msg=k)
