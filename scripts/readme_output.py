"""Regenerates the README's sample output from real runs, so it cannot go stale.

Runs the README's workflow on this machine in a scratch directory: `pblrl run` of
experiments/default.yaml stopped by SIGINT after its second checkpoint, `pblrl info`, `pblrl resume`,
`pblrl plot`, `pblrl certify --all`, then rewrites the block between the markers
`<!-- readme-output:begin -->` and `<!-- readme-output:end -->` in README.md and the figures in
docs/img/ (default_returns.png, default_returns_bounds.png).

    python scripts/readme_output.py            # about two minutes on 2 CPU cores
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEGIN, END = "<!-- readme-output:begin -->", "<!-- readme-output:end -->"


def pblrl(args: list, cwd: str, env: dict) -> str:
    r = subprocess.run([sys.executable, "-m", "pblrl_jax.cli", *args], cwd=cwd, env=env,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"pblrl {' '.join(args)} failed ({r.returncode}):\n{r.stderr}")
    return r.stderr + r.stdout  # messages and the bar first, then the final line


def clean(text: str) -> str:
    """A progress bar keeps its final state only; the home directory is not shown."""
    out = []
    for line in text.replace("\r", "\n").splitlines():
        line = line.rstrip().replace(os.path.expanduser("~"), "~")
        if not line.strip():
            continue
        if "%|" in line and out and "%|" in out[-1]:
            out[-1] = line  # the same bar, later
        else:
            out.append(line)
    return "\n".join(out)


def main() -> None:
    work = tempfile.mkdtemp(prefix="pblrl-readme-")
    env = dict(os.environ, PYTHONPATH=ROOT)
    os.symlink(os.path.join(ROOT, "experiments"), os.path.join(work, "experiments"))
    blocks = []
    try:
        # --overwrite: the README's first command already made runs/default.
        cmd = ["run", "experiments/default.yaml", "--out", "runs/default", "--overwrite"]
        p = subprocess.Popen([sys.executable, "-m", "pblrl_jax.cli", *cmd], cwd=work, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ckpt = os.path.join(work, "runs", "default", "checkpoints")
        while p.poll() is None:
            steps = [n for n in os.listdir(ckpt) if n.isdigit()] if os.path.isdir(ckpt) else []
            if len(steps) >= 3:  # task 0 and two more
                p.send_signal(signal.SIGINT)
                break
            time.sleep(0.05)
        out, err = p.communicate()
        blocks.append(("$ pblrl run experiments/default.yaml --out runs/default --overwrite   "
                       "# Ctrl-C after a few chunks", clean(err + out)))
        info = pblrl(["info", "runs/default"], work, env)
        keep = ("status:", "checkpoints:", "last meta:")
        blocks.append(("$ pblrl info runs/default            # while it runs, or after",
                       "\n".join(x for x in info.splitlines() if x.startswith(keep))))
        blocks.append(("$ pblrl resume runs/default          # after Ctrl-C, SIGTERM or kill -9",
                       clean(pblrl(["resume", "runs/default"], work, env))))
        blocks.append(("$ pblrl plot runs/default            # runs/default/plots/returns.png "
                       "and returns_bounds.png",
                       clean(pblrl(["plot", "runs/default"], work, env))))
        cert = pblrl(["certify", "runs/default", "--tasks", "200", "--all"], work, env)
        last = cert.strip().split(os.path.join(work, "runs", "default") + ": window")[-1]
        blocks.append(("$ pblrl certify runs/default --tasks 200 --all   # every kept checkpoint; "
                       "the last shown",
                       clean("runs/default: window" + last).replace(work + os.sep, "")))
        # The figures: the README shows the certified run's.
        img = os.path.join(ROOT, "docs", "img")
        pblrl(["plot", "runs/default", "--out", os.path.join(img, "default_returns.png")], work,
              env)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = "\n\n".join(f"    {head}\n" + "\n".join(f"    {x}" for x in body.splitlines())
                       for head, body in blocks)
    readme = os.path.join(ROOT, "README.md")
    src = open(readme).read()
    if BEGIN not in src or END not in src:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} block")
    new = re.sub(re.escape(BEGIN) + r".*?" + re.escape(END),
                 lambda _: f"{BEGIN}\n{text}\n{END}", src, flags=re.S)
    open(readme, "w").write(new)
    print(text)


if __name__ == "__main__":
    main()
