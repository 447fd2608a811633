"""One-line errors that say where and what to do: a plug-in's step that does not trace names
the plug-in's file and line (and `--debug` / PBLRL_DEBUG=1 adds the traceback); a missing
optional package names the extra that installs it; the compile ticker draws one stderr line.
Nothing here compiles."""

import io
import os
import tomllib

import pytest

from pblrl_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PLUGIN = '''
import jax.numpy as jnp
from pblrl_jax.core.methods import register_method
from pblrl_jax.core.methods.common import finetune, init_distribution


def init(ctx, cfg, key):
    return init_distribution(ctx, cfg, key).mu


def task_step(ctx, mu, key, env_params, task_index, cfg):
    theta, returns, steps = finetune(ctx, cfg, key, mu, env_params, cfg.finetune_episodes)
    if returns.mean() > 0:  # a Python `if` on a tracer: TracerBoolConversionError
        mu = theta
    return mu, {"finetune_returns": returns, "steps": steps}


register_method("branchy", init, task_step, overwrite=True)
'''


@pytest.fixture
def bad_plugin(tmp_path):
    from pblrl_jax.core import methods
    from pblrl_jax.runs import plugins

    (tmp_path / "branchy.py").write_text(PLUGIN)
    cfg = tmp_path / "e.yaml"
    cfg.write_text("plugins: [branchy.py]\nenv: cartpole-goal\nmethod: branchy\nseeds: 1\n"
                   "tasks: 2\nhorizon: 10\nepisodes: {cost: 1, finetune: 2}\n")
    yield str(cfg), str(tmp_path / "branchy.py")
    methods.REGISTRY.pop("branchy", None)
    plugins._LOADED.pop(str(tmp_path / "branchy.py"), None)


def _line_of(path: str, text: str) -> int:
    return next(i for i, ln in enumerate(open(path), 1) if text in ln)


@pytest.mark.unit
def test_a_plugin_step_that_does_not_trace_names_its_file_and_line(bad_plugin, tmp_path,
                                                                     capsys, monkeypatch):
    cfg, path = bad_plugin
    monkeypatch.delenv("PBLRL_DEBUG", raising=False)
    out = str(tmp_path / "o")
    assert cli.main(["run", cfg, "--out", out, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "task_step cannot be traced: TracerBoolConversionError" in err
    assert err.endswith(f"(at {path}:{_line_of(path, 'if returns.mean()')})"), err
    # --debug (anywhere on the line, or before the command) and PBLRL_DEBUG=1: the traceback,
    # through the plug-in's frame, then the same last line.
    for argv, debug_env in ((["run", cfg, "--out", out, "--quiet", "--debug"], None),
                            (["--debug", "run", cfg, "--out", out], None),
                            (["run", cfg, "--out", out], "1")):
        if debug_env:
            monkeypatch.setenv("PBLRL_DEBUG", debug_env)
        assert cli.main(argv) == 2
        text = capsys.readouterr().err
        assert "Traceback (most recent call last)" in text and f'File "{path}"' in text
        assert text.strip().splitlines()[-1] == err


@pytest.mark.unit
def test_optional_packages_are_in_the_extra_their_feature_names(monkeypatch, tmp_path):
    extras = tomllib.load(open(os.path.join(ROOT, "pyproject.toml"), "rb"))["project"][
        "optional-dependencies"]
    names = {k: {v.split(">")[0].split("[")[0] for v in vs} for k, vs in extras.items()}
    assert {"wandb", "tensorboard"} <= names["track"]
    assert {"pandas", "pyarrow"} <= names["export"]
    assert "pandas" in names["pandas"] and "pandas" in names["test"]  # as before
    from pblrl_jax.runs.errors import RunDirError
    from pblrl_jax.viz import export

    monkeypatch.setattr(export, "_importable", lambda module: False)
    with pytest.raises(RunDirError) as e:
        export.write(str(tmp_path), str(tmp_path / "x.parquet"), "parquet")
    assert '--parquet needs pyarrow: pip install pyarrow (it is in the export extra: ' \
           'pip install -e ".[export]"), or use --csv' == str(e.value)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.unit
def test_the_compile_ticker_draws_one_line_with_its_seconds(monkeypatch):
    from pblrl_jax.runs import console

    term = _Terminal()
    monkeypatch.setattr("sys.stderr", term)
    t = console.Ticker(every=0.01).start("run: compiling run_chunk for 20 tasks")
    import time

    time.sleep(0.1)
    t.done("run: compiled run_chunk for 20 tasks in 0.1 s")
    text = term.getvalue()
    assert text.count("run: compiling run_chunk for 20 tasks... 0 s") >= 2  # redrawn
    assert text.endswith("\r\x1b[Krun: compiled run_chunk for 20 tasks in 0.1 s\n")
    # Not a terminal (a log file): the final line only, as before the ticker.
    log = io.StringIO()
    monkeypatch.setattr("sys.stderr", log)
    t = console.Ticker(every=0.01).start("compiling")
    time.sleep(0.05)
    t.done("compiled in 0.1 s")
    assert log.getvalue() == "compiled in 0.1 s\n"
    # --quiet: nothing.
    monkeypatch.setattr("sys.stderr", term)
    before = term.getvalue()
    t = console.Ticker(quiet=True, every=0.01).start("compiling")
    t.done("compiled")
    assert term.getvalue() == before
