"""The public face (`pblrl_jax`'s names) and the flat layout's module paths as deprecated
aliases of the very same modules."""

import importlib
import subprocess
import sys

import pytest

import pblrl_jax
from pblrl_jax import legacy_names

pytestmark = pytest.mark.unit


def test_the_face_names_their_homes():
    from pblrl_jax.analysis import certify
    from pblrl_jax.core import config, loop, metrics
    from pblrl_jax.runs import experiment

    assert pblrl_jax.Config is config.Config and pblrl_jax.PAPER is config.PAPER
    assert pblrl_jax.make_train is loop.make_train and pblrl_jax.task_returns is metrics.task_returns
    assert pblrl_jax.run is experiment.run and pblrl_jax.save is experiment.save
    assert pblrl_jax.certify is certify.certify
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        pblrl_jax.nope  # noqa: B018


@pytest.mark.parametrize("old", sorted(legacy_names.MOVED))
def test_old_paths_are_the_new_modules(old):
    new = legacy_names.new_name(old)
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        sys.modules.pop(old, None)
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(new) and mod.__spec__.name == new
    vars(pblrl_jax).pop(old.split(".")[1], None)  # the import bound it on the package: unbind


def test_old_submodule_paths_and_certify():
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", """
import pblrl_jax.methods.maml as a, pblrl_jax.core.methods.maml as b
from pblrl_jax.yaml_config import parse
import pblrl_jax, pblrl_jax.certify
from pblrl_jax.analysis.certify import certify
assert a is b and parse.__module__ == 'pblrl_jax.runs.experiment_file'
assert callable(pblrl_jax.certify) and pblrl_jax.certify.certify is certify
print('ok')
"""], capture_output=True, text=True)
    assert out.stdout.strip().endswith("ok"), out.stderr[-2000:]
