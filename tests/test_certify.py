import numpy as np
import pytest

from pblrl_jax import bounds, experiment
from pblrl_jax.certify import FIELDS, certify
from pblrl_jax.config import Config
from pblrl_jax.loop import make_train

TINY = Config(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=3,
              init_std=0.1)


@pytest.fixture(scope="module")
def run():
    tr = make_train(TINY)
    return tr, experiment.run(TINY, n_seeds=2, n_tasks=7, trainer=tr)


def test_certificate_fields_and_consistency(run):
    tr, res = run
    certs = certify(tr, res.state, n_tasks=50, batch=20)
    assert len(certs) == 2
    m = res.metrics
    for i, cert in enumerate(certs):
        assert set(cert) == set(FIELDS)
        # The last window closed at task 6 (0-based 5): its recorded bound is reproduced.
        np.testing.assert_allclose(cert["window_cost"], m["window_cost"][i, 5], rtol=1e-5)
        np.testing.assert_allclose(cert["kl"], m["kl"][i, 5], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(cert["bound_klinv"], m["bound_klinv"][i, 5], rtol=1e-5)
        assert cert["bound_klinv"] <= cert["bound_sqrt"] and cert["bound_klinv"] <= cert["bound_klinv_mc"]
        assert 0 <= cert["heldout_cost"] <= cert["heldout_test_bound"] <= 1
        assert cert["heldout_below_bound_klinv"] == (cert["heldout_cost"] < cert["bound_klinv"])
        assert cert["tasks_trained"] == 7 and cert["window_tasks"] == 3


def test_heldout_is_deterministic_and_independent_of_batching(run):
    tr, res = run
    a = certify(tr, res.state, n_tasks=30, batch=30)
    b = certify(tr, res.state, n_tasks=30, batch=30)
    assert a == b
    c = certify(tr, res.state, n_tasks=30, batch=10)
    np.testing.assert_allclose([x["heldout_cost"] for x in c], [x["heldout_cost"] for x in a],
                               rtol=1e-5)


def test_certify_errors(run):
    tr, res = run
    with pytest.raises(ValueError, match="--delta=1.5"):
        certify(tr, res.state, n_tasks=10, delta=1.5)
    with pytest.raises(ValueError, match="--tasks=0"):
        certify(tr, res.state, n_tasks=0)
