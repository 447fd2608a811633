"""Plug-in methods and families (docs/EXTENDING.md): the documented example runs as written."""

import importlib.util
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import registry
from pblrl_jax.core import methods
from pblrl_jax import cli
from pblrl_jax.core.config import Config, traced
from pblrl_jax.core.loop import make_train

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DOC = open(os.path.join(ROOT, "docs", "EXTENDING.md")).read()
PLUGIN = os.path.join(ROOT, "experiments", "plugins", "reptile_and_uniform_goals.py")


@pytest.fixture(autouse=True)
def _restore_registries():
    """Registrations are process-global: each test here leaves the tables as it found them (so
    later modules see only the built-in methods and families)."""
    from pblrl_jax.runs import plugins

    saved = dict(methods.REGISTRY), dict(registry.FAMILIES), dict(plugins._LOADED)
    yield
    for table, old in zip((methods.REGISTRY, registry.FAMILIES, plugins._LOADED), saved):
        table.clear()
        table.update(old)


def _block(name: str) -> str:
    m = re.search(rf"<!-- {name}:begin -->\n```python\n(.*?)```\n<!-- {name}:end -->", DOC, re.S)
    assert m, name
    return m.group(1)


def test_the_doc_shows_the_example_file_verbatim():
    assert _block("extending-example") == open(PLUGIN).read()


def test_the_docs_python_example_runs(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    exec(compile(_block("extending-python"), "EXTENDING.md", "exec"), {})
    assert capsys.readouterr().out.strip() == "(2, 4)"


def test_the_plugin_experiment_runs_resumes_and_exports(tmp_path, env, capsys):
    out = str(tmp_path / "plug")
    cfg = os.path.join(ROOT, "experiments", "plugin_example.yaml")
    assert cli.main(["run", cfg, "--seeds", "2", "--tasks", "4", "--chunk", "2",
                     "--set", "horizon=30", "--out", out, "--quiet", "--no-plot"]) == 0
    # resume reads config.yaml, which names the plug-in by its absolute path; tasks may grow
    path = os.path.join(out, "config.yaml")
    text = open(path).read()
    assert "reptile_and_uniform_goals.py" in text and "\ntasks: 4\n" in text
    open(path, "w").write(text.replace("\ntasks: 4\n", "\ntasks: 6\n"))
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert cli.main(["export", out, "--csv", str(tmp_path / "p.csv")]) == 0
    assert "12 rows written" in capsys.readouterr().out


def test_reptile_moves_mu_by_its_own_step_toward_the_finetuned_weights():
    spec = importlib.util.spec_from_file_location("reptile_plugin_test", PLUGIN)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    base = Config(env="cartpole-goal-uniform", method="reptile", horizon=30, cost_episodes=2,
                  finetune_episodes=2, episodes_per_update=1)
    tr = make_train(base)
    st = jax.tree.map(lambda x: x[0], tr.init(jnp.arange(1)))
    mus = [np.asarray(tr.task(st, traced(base.replace(reptile_lr=r)))[0].method)
           for r in (0.5, 1.0)]
    mu0 = np.asarray(st.method)
    assert not np.allclose(mus[1], mu0)
    np.testing.assert_allclose(mus[0], (mu0 + mus[1]) / 2, rtol=1e-5, atol=1e-6)


def test_a_plugin_declares_and_validates_its_own_hyper_parameter():
    spec = importlib.util.spec_from_file_location("reptile_plugin_test", PLUGIN)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    c = Config.create(env="cartpole-goal-uniform", method="reptile", reptile_lr=0.25)
    assert c.options.lr == 0.25 and c.to_dict()["reptile_lr"] == 0.25
    assert Config.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="config reptile_lr=2.0 is invalid: allowed a number"):
        c.replace(reptile_lr=2.0)
    with pytest.raises(ValueError, match="it is an option of method 'reptile'"):
        Config.create(reptile_lr=0.25)  # PB-LRL has no such option
    with pytest.raises(ValueError, match="option key 'reptile_lr' is taken by method"):
        methods.register_method("another", lambda *a: 0, lambda *a: 0,
                                options=methods.REGISTRY["reptile"].options)


def test_registration_refuses_taken_and_bad_names():
    with pytest.raises(ValueError, match="'pblrl' is registered already"):
        methods.register_method("pblrl", lambda *a: 0, lambda *a: 0, overwrite=True)
    methods.register_method("my-test-method", lambda *a: 0, lambda *a: 0)
    try:
        with pytest.raises(ValueError, match="overwrite=True replaces it"):
            methods.register_method("my-test-method", lambda *a: 0, lambda *a: 0)
    finally:
        methods.REGISTRY.pop("my-test-method")
    with pytest.raises(ValueError, match="must take max_steps"):
        registry.register_family("my-family", lambda width=1.0: None)
    with pytest.raises(ValueError, match="registered already"):
        registry.register_family("cartpole-goal", lambda max_steps=300: None)
    with pytest.raises(ValueError, match="not starting with 'gymnax/'"):
        registry.register_family("gymnax/x", lambda max_steps=300: None)


def test_a_bad_plugin_is_a_one_line_config_error(tmp_path, capsys):
    bad = tmp_path / "bad.py"
    bad.write_text("raise RuntimeError('boom')\n")
    cfg = tmp_path / "e.yaml"
    cfg.write_text("plugins: [bad.py]\nenv: cartpole-goal\n")
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "plugin 'bad.py' could not be imported: RuntimeError: boom" in err
    assert len(err.splitlines()) == 1
