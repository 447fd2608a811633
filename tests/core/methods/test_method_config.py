"""Each method owns its configuration (`methods.method`): flat keys route into `Config.options`,
another method's option is refused unless at its default, stored identities keep the first
release's flat shape, and the shell asks capability flags instead of names."""

import numpy as np
import pytest

from pblrl_jax.core import methods

from pblrl_jax.runs import runformat, experiment_file as yaml_config
from pblrl_jax.core.config import Config, stack, traced_keys
from pblrl_jax.core.methods.maml import MAMLConfig
from pblrl_jax.core.methods.pblrl import AdaptiveNConfig, PBLRLConfig

pytestmark = pytest.mark.unit  # fast: nothing here compiles a run


def test_flat_keys_build_the_methods_own_config_and_round_trip():
    c = Config.create(method="maml", maml_order=1, maml_lr=0.3)
    assert c.options == MAMLConfig(lr=0.3, order=1)
    assert c.to_dict()["maml_order"] == 1 and Config.from_dict(c.to_dict()) == c
    assert c.replace(maml_lr=0.5).options.lr == 0.5
    assert c.replace(method="pblrl").options == PBLRLConfig()  # a new method, its defaults
    on = Config.create(adaptive_n={"n_max": 40})
    assert on.options.adaptive_n == AdaptiveNConfig(n_min=10, n_max=40, n_init=10)
    assert on.options.adaptive and not on.options.buffered


def test_another_methods_option_is_refused_unless_at_its_default():
    assert Config.create(maml_order=2, maml_lr=0.1).options == PBLRLConfig()  # a stored file's form
    assert Config.create(method="maml", adaptive_n=False).options == MAMLConfig()
    with pytest.raises(ValueError, match="config maml_order=1 is invalid: allowed the default "
                                         r"\(2\) for method 'pblrl': it is an option of method "
                                         "'maml'"):
        Config.create(maml_order=1)
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['maml_ordr'\]"):
        Config.create(method="maml", maml_ordr=1)


def test_stored_mapping_keeps_the_first_release_shape():
    d = runformat.config_mapping(Config())
    assert d["maml_order"] == 2 and d["maml_lr"] == 0.1  # every method's stored config has them
    assert not {"adaptive_n", "meta_steps", "maml_estimator", "parallel_tasks"} & set(d)
    m = runformat.config_mapping(Config.create(method="maml", maml_lr=0.3, maml_estimator="lvc"))
    assert m["maml_lr"] == 0.3 and m["maml_order"] == 2 and m["maml_estimator"] == "lvc"


def test_a_method_list_gives_each_option_to_its_own_method(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("env: cartpole-goal\nmethod: [pblrl, maml]\nmaml_order: 1\nmeta_steps: 2\n")
    pb, ml = yaml_config.load(str(p)).runs
    assert pb.config.options.meta_steps == 2 and ml.config.options == MAMLConfig(order=1)


def test_traced_options_are_leaves_and_stack_for_a_sweep():
    assert "maml_lr" in traced_keys("maml") and "maml_lr" not in traced_keys("pblrl")
    a, b = Config.create(method="maml"), Config.create(method="maml", maml_lr=0.3)
    assert "maml_order" in a.static_part() and "maml_lr" not in a.static_part()
    np.testing.assert_allclose(np.asarray(stack([a, b]).options.lr), [0.1, 0.3])


def test_capability_flags_replace_name_tests():
    assert methods.get("pblrl").has_bound and not methods.get("maml").has_bound
    assert methods.uses_window("maml") and not methods.uses_window("single_task")
    assert all(methods.get(n).parallel for n in methods.BUILTIN)
    with pytest.raises(ValueError, match="method='nope' is invalid: allowed one of"):
        methods.get("nope")
