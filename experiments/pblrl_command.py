"""What the experiment scripts share: running the `pblrl` command in a subprocess (its own
process, as a user would, so checkpoints, resume and locks are the real ones) and writing a
results table as OUT/<stem>.md and OUT/<stem>.json."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def pblrl(*args: str) -> str:
    """Runs `pblrl ARGS...` with this interpreter; returns its stdout, or exits with its stderr."""
    cmd = [sys.executable, "-m", "pblrl_jax.cli", *args]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return res.stdout


def write_table(out_dir: str, stem: str, markdown: str, rows: list) -> None:
    """OUT/<stem>.md (the table) and OUT/<stem>.json (the rows), then prints the table."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{stem}.md"), "w") as f:
        f.write(markdown + "\n")
    with open(os.path.join(out_dir, f"{stem}.json"), "w") as f:
        json.dump(rows, f, indent=1)
    print(markdown)
