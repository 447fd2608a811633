"""scripts/slurm_array.sbatch's own range arithmetic for SEEDS=7 PER_JOB=3 (jobs 0 to 2, each
run against a stand-in `pblrl` that records its arguments: no SLURM here), then the three
commands it gives run for real and merged: the merge is the 7-seed run with --seed-groups 7
(groups of gcd(7, 3) = 1 seed), bit for bit, and says so."""

import os
import subprocess

import numpy as np
import yaml

from pblrl_jax import cli
from pblrl_jax.runs import metrics_store

from conftest import TINY  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCRIPT = os.path.join(REPO, "scripts", "slurm_array.sbatch")


def _script_args(tmp_path, task_id: int, **env) -> list:
    fake = tmp_path / "bin" / "pblrl"
    fake.parent.mkdir(exist_ok=True)
    fake.write_text('#!/bin/bash\nprintf "%s\\n" "$@" > "$PBLRL_ARGS"\n')
    fake.chmod(0o755)
    out = tmp_path / f"args-{task_id}"
    run_env = dict(os.environ, PATH=f"{fake.parent}:{os.environ['PATH']}",
                   SLURM_ARRAY_TASK_ID=str(task_id), PBLRL_ARGS=str(out), **env)
    subprocess.run(["bash", SCRIPT], check=True, cwd=tmp_path, env=run_env)
    return out.read_text().split()


def test_the_array_scripts_jobs_merge_for_uneven_parts(tmp_path, env, monkeypatch, capsys):
    cfg = tmp_path / "tiny7.yaml"
    cfg.write_text(yaml.safe_dump(dict(TINY, seeds=7, tasks=4)))
    jobs = [_script_args(tmp_path, i, CONFIG=str(cfg), SEEDS="7", PER_JOB="3")
            for i in range(3)]
    ranges = [a[a.index("--seed-ids") + 1] for a in jobs]
    groups = [a[a.index("--seed-groups") + 1] for a in jobs]
    assert ranges == ["0:3", "3:6", "6:7"] and groups == ["3", "3", "1"]
    assert _script_args(tmp_path, 1, SEEDS="12", PER_JOB="8")[3:6] == [
        "8:12", "--seed-groups", "1"]  # gcd(12, 8) = 4: 4 seeds, one group of 4
    monkeypatch.chdir(tmp_path)
    for args in jobs:
        assert args[:2] == ["run", str(cfg)] and "--resume-if-exists" in args
        assert cli.main(args + ["--no-plot"]) == 0
    outs = [a[a.index("--out") + 1] for a in jobs]
    capsys.readouterr()
    assert cli.main(["merge", "merged", *outs, "--no-plot"]) == 0
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert ("merged 3 runs: seeds 0:7, 4 tasks" in line and "1 seed per seed group: equal bit "
            "for bit to the run of these 7 seeds with --seed-groups 7" in line), line
    assert cli.main(["run", str(cfg), "--seed-groups", "7", "--out", "single", "--quiet",
                     "--no-plot"]) == 0
    a, b = metrics_store.load_metrics("merged")[0], metrics_store.load_metrics("single")[0]
    assert sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
