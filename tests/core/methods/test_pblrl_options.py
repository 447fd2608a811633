"""PB-LRL's options (docs/EXTENSIONS.md): adaptive N and importance-sampled meta steps."""

import math
import os

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import pytest

from pblrl_jax.analysis import certify

from pblrl_jax.runs import experiment, runformat, sweep
from pblrl_jax.core.config import Config, traced
from pblrl_jax.core.distributions import DiagGaussian
from pblrl_jax.core.loop import make_train
from pblrl_jax.core.methods.pblrl import TaskBuffer, importance_cost_grad, importance_weights

SMALL = dict(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1)
GOLDEN = os.path.join(os.path.dirname(__file__), "..", "..", "data", "pblrl_metrics_before_options.npz")
ADAPTIVE = {"n_min": 2, "n_max": 8, "n_init": 3, "grow": 2.0, "z": 0.5}


@pytest.mark.parametrize("name,kw", [
    ("default", {}), ("sum_sgd", dict(grad_reduction="sum", meta_optimizer="sgd", beta=1e-3))])
def test_options_off_give_the_metrics_from_before_the_options(name, kw):
    """Written by the commit before adaptive_n / meta_steps existed (2 seeds x 12 tasks), with
    the kernels every run used then ("reference")."""
    golden = np.load(GOLDEN)
    c = Config(N=3, kernels="reference", **SMALL, **kw)
    tr = make_train(c)
    _, m = tr.run_chunk(tr.init(jnp.arange(2)), traced(c), 12)
    keys = sorted(k.split("/", 1)[1] for k in golden.files if k.startswith(name + "/"))
    assert keys == sorted(m)  # no metric added, none lost
    # Not bit-equality: XLA's CPU code follows the host's vector ISA, and an AVX-512 host
    # rounded a few ops differently from the host that wrote the file (2 of 24 `default`
    # values 1 ulp apart, same jaxlib). A change of the arithmetic moves these by far more than 1e-5.
    same_build = str(golden["jaxlib_version"]) == jaxlib.__version__
    rtol, atol = (1e-5, 1e-6) if same_build else (1e-4, 1e-5)  # another XLA rounds more freely
    for k in keys:
        want, got = golden[f"{name}/{k}"], np.asarray(m[k])
        np.testing.assert_allclose(got, want, rtol=rtol, atol=atol, err_msg=k)


def test_default_identity_unchanged_by_the_new_fields():
    c = Config(kernels="reference")  # the default before `kernels` existed
    from pblrl_jax.runs.runformat import config_mapping

    assert not {"adaptive_n", "meta_steps", "meta_ess_min", "meta_buffer", "kernels"} \
        & set(config_mapping(c))
    spec = runformat.RunSpec(config=c, seeds=10, tasks=2000, chunk=50, checkpoint_every=50,
                               keep=3)
    assert spec.identity_hash() == "50345b5dd7cb72fa"  # the hash runs made before them carry
    on = Config.create(adaptive_n={"n_max": 40}, meta_steps=3)
    d = on.to_dict()
    assert d["adaptive_n"] == {"n_min": 10, "n_max": 40, "n_init": 10, "grow": 2.0, "z": 1.0}
    assert d["meta_buffer"] == 40 and Config.from_dict(d) == on


@pytest.mark.parametrize("kw,needle", [
    (dict(adaptive_n={"nmin": 3}), "adaptive_n.nmin=3 is invalid: allowed keys ['grow', "),
    (dict(adaptive_n={"n_min": 30, "n_max": 20}), "adaptive_n.n_max=20"),
    (dict(adaptive_n={"n_init": 200}), "adaptive_n.n_init=200"),
    (dict(adaptive_n={"grow": 1.0}), "adaptive_n.grow=1.0 is invalid: allowed a number > 1"),
    (dict(adaptive_n="yes"), "adaptive_n='yes' is invalid"),
    (dict(meta_steps=0), "meta_steps=0 is invalid: allowed an integer >= 1"),
    (dict(meta_steps=3, meta_buffer=10), "meta_buffer=10 is invalid: allowed an integer >= N=50"),
    (dict(meta_ess_min=1.5), "meta_ess_min=1.5"),
    (dict(method="maml", meta_steps=2), "option of method 'pblrl'"),
    (dict(method="single_task", adaptive_n=True), "option of method 'pblrl'"),
])
def test_bad_option_values_are_named(kw, needle):
    with pytest.raises(ValueError, match=None) as e:
        Config.create(**kw)
    assert needle in str(e.value)


@pytest.fixture(scope="module")
def adaptive_run():
    c = Config.create(N=50, adaptive_n=ADAPTIVE, **SMALL)
    return c, experiment.run(c, n_seeds=3, n_tasks=50, chunk_size=25)


def test_adaptive_windows_follow_the_rule_from_recorded_costs(adaptive_run):
    """Each window is as long as its recorded window_n, and each window_n follows from the two
    windows before it (re-derived here in numpy from the per-task costs)."""
    c, res = adaptive_run
    m, a = res.metrics, ADAPTIVE
    lengths = set()
    for s in range(3):
        ends = np.nonzero(m["is_meta"][s])[0]
        starts = np.concatenate([[0], ends[:-1] + 1])
        n_rec = m["window_n"][s, ends]
        np.testing.assert_array_equal(n_rec, ends - starts + 1)
        assert np.isnan(m["window_n"][s][~m["is_meta"][s]]).all()
        n, prev = a["n_init"], None
        for i, (b, e) in enumerate(zip(starts, ends)):
            assert n_rec[i] == n, (s, i)
            costs = m["cost"][s, b:e + 1].astype(np.float64)
            mean = costs.mean()
            np.testing.assert_allclose(m["window_cost"][s, e], mean, rtol=1e-5)
            var_mean = costs.var(ddof=1) / len(costs) if len(costs) > 1 else 0.0
            if prev is not None:
                d, tol = mean - prev[0], a["z"] * math.sqrt(var_mean + prev[1])
                if d > tol + 1e-6:
                    n = min(math.ceil(n * a["grow"]), a["n_max"])
                elif abs(d) < tol - 1e-6:
                    n = max(math.floor(n / a["grow"]), a["n_min"])
                elif d < -tol - 1e-6:
                    pass
                else:  # too close to the threshold to re-derive in float64
                    n = int(m["window_n"][s, ends[i + 1]]) if i + 1 < len(ends) else n
            prev = (mean, var_mean)
            lengths.add(int(n_rec[i]))
    assert len(lengths) > 1, "the rule never changed N: the test would not see a wrong rule"
    assert min(lengths) >= a["n_min"] and max(lengths) <= a["n_max"]


def test_adaptive_n_is_fixed_before_the_windows_first_task(adaptive_run):
    """Task by task, the state's window length changes only at the task that closes a window."""
    c, _ = adaptive_run
    tr = make_train(c)
    st = jax.tree.map(lambda x: x[0], tr.init(jnp.arange(1)))
    step = jax.jit(tr.task)
    n_prev = float(st.method.adaptive.n)
    changed = 0
    for _ in range(40):
        st, m = step(st, traced(c))
        n_now = float(st.method.adaptive.n)
        if not bool(m["is_meta"]):
            assert n_now == n_prev
        changed += n_now != n_prev
        n_prev = n_now
    assert changed > 0


def test_bounds_use_each_windows_own_n(adaptive_run):
    from pblrl_jax.core import bounds

    c, res = adaptive_run
    m = res.metrics
    s, e = np.nonzero(m["is_meta"])
    got = m["bound_sqrt"][s, e]
    want = bounds.sqrt_bound(m["window_cost"][s, e], m["kl"][s, e], m["window_n"][s, e], c.delta)
    np.testing.assert_allclose(got, np.asarray(want), rtol=1e-6)


def test_certify_groups_seeds_whose_last_windows_differ(adaptive_run):
    c, res = adaptive_run
    n_last = np.asarray(res.state.method.last_window.n)
    if len(set(n_last.tolist())) == 1:
        pytest.skip("the seeds' last windows happen to agree")
    certs = certify.certify(make_train(c), res.state, n_tasks=4, samples_per_task=2)
    assert [x["seed"] for x in certs] == [0, 1, 2]
    assert [x["window_tasks"] for x in certs] == n_last.astype(int).tolist()


def _gaussians():
    behaviour = DiagGaussian(mu=jnp.array([0.2, -0.1, 0.4]), log_var=jnp.log(jnp.array([0.3, 0.5, 0.2])))
    near = DiagGaussian(mu=behaviour.mu + jnp.array([0.05, -0.04, 0.03]),
                        log_var=behaviour.log_var + jnp.array([0.05, -0.05, 0.02]))
    return behaviour, near


def _smooth_cost(theta):
    """A smooth cost in [0, 1] of f32[3]."""
    return jax.nn.sigmoid(jnp.sin(2.0 * theta[0]) + theta[1] * theta[2] - 0.5 * theta[1])


def test_weights_at_the_behaviour_distribution_give_the_recorded_cost_and_gradient():
    behaviour, _ = _gaussians()
    eps = jax.random.normal(jax.random.PRNGKey(0), (7, 3))
    theta = behaviour.mu + behaviour.std * eps
    costs = jax.vmap(_smooth_cost)(theta)
    grads = jax.vmap(jax.grad(_smooth_cost))(theta)
    pad = lambda x: jnp.concatenate([x, 9.0 * jnp.ones((3,) + x.shape[1:])])  # stale rows
    buf = TaskBuffer(theta=pad(theta), grad=pad(grads), cost=pad(costs))
    w, ess = importance_weights(behaviour, behaviour, buf.theta, jnp.float32(7))
    np.testing.assert_allclose(np.asarray(w), [1 / 7] * 7 + [0] * 3, rtol=1e-6)
    np.testing.assert_allclose(float(ess), 7.0, rtol=1e-5)
    np.testing.assert_allclose(float(w @ buf.cost), float(costs.mean()), rtol=1e-6)
    g = importance_cost_grad(behaviour, buf, w)
    # The recorded (reparameterisation) gradient of the loop: (g, g * eps * std / 2), averaged.
    np.testing.assert_allclose(np.asarray(g.mu), np.asarray(grads.mean(0)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(g.log_var),
                               np.asarray((grads * eps * behaviour.std * 0.5).mean(0)),
                               rtol=1e-4, atol=1e-7)


def test_importance_sampled_cost_and_gradient_match_monte_carlo_at_a_nearby_p():
    behaviour, near = _gaussians()
    n = 40000
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    theta = behaviour.mu + behaviour.std * jax.random.normal(k1, (n, 3))
    buf = TaskBuffer(theta=theta, grad=jax.vmap(jax.grad(_smooth_cost))(theta),
                     cost=jax.vmap(_smooth_cost)(theta))
    w, ess = importance_weights(near, behaviour, buf.theta, jnp.float32(n))
    assert 0.9 * n < float(ess) < n
    is_cost = float(w @ buf.cost)
    is_grad = importance_cost_grad(near, buf, w)

    # Monte Carlo under `near` itself, with autodiff through the reparameterisation.
    eps = jax.random.normal(k2, (n, 3))

    def mc_cost(d):
        return jnp.mean(jax.vmap(_smooth_cost)(d.mu + d.std * eps))

    mc, mc_grad = jax.value_and_grad(mc_cost)(near)
    per_sample = jax.vmap(_smooth_cost)(near.mu + near.std * eps)
    se = float(jnp.std(per_sample)) / math.sqrt(n)
    assert abs(is_cost - float(mc)) < 5 * se * 1.5 + 1e-4
    for a, b in ((is_grad.mu, mc_grad.mu), (is_grad.log_var, mc_grad.log_var)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=0.01)
    # ... and the estimate moved: the nearby P' is not the behaviour distribution's value.
    assert abs(is_cost - float(buf.cost.mean())) > 10 * se


def test_meta_steps_take_guarded_steps_vmapped_over_seeds_and_a_grid():
    c = Config.create(N=4, meta_steps=3, meta_buffer=6, beta=3e-4, **SMALL)
    res = experiment.run(c, n_seeds=2, n_tasks=12, chunk_size=12)
    m = res.metrics
    meta = m["is_meta"]
    taken = m["meta_steps_taken"][meta]
    assert ((taken >= 1) & (taken <= 3)).all() and (taken > 1).any()
    assert (m["meta_ess"][meta] >= c.options.meta_ess_min - 1e-6).all() | (taken == 1).all()
    assert np.isnan(m["meta_ess"][~meta]).all()
    # A grid over N (traced) with the same buffer: each point equals its own run.
    points = [{"N": 4}, {"N": 6}]
    configs = [c.replace(**p) for p in points]
    out = sweep.run_configs(configs, n_seeds=2, n_tasks=12)
    for g, cg in enumerate(configs):
        own = m if cg == c else experiment.run(cg, n_seeds=2, n_tasks=12, chunk_size=12).metrics
        for k in ("window_cost", "meta_ess", "meta_steps_taken", "cost"):
            np.testing.assert_allclose(out.metrics[k][g], own[k], rtol=1e-4, atol=1e-6,
                                       err_msg=k)


def test_one_meta_step_with_the_buffer_equals_the_default():
    """meta_steps = 2 whose extra step is never allowed (meta_ess_min = 1) learns exactly as
    meta_steps = 1: the buffer and the guard change nothing else."""
    c1 = Config(N=3, **SMALL)
    c2 = c1.replace(meta_steps=2, meta_ess_min=1.0)
    r1 = experiment.run(c1, n_seeds=2, n_tasks=9, chunk_size=9).metrics
    r2 = experiment.run(c2, n_seeds=2, n_tasks=9, chunk_size=9).metrics
    assert (r2["meta_steps_taken"][r2["is_meta"]] == 1).all()
    for k in r1:
        np.testing.assert_array_equal(r1[k], r2[k], err_msg=k)
