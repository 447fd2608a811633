import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.core.methods.maml import adapt, post_adaptation_loss, split_episodes
from pblrl_jax.core.policy import make_policy
from pblrl_jax.core.rollout import Trajectory
from pblrl_jax.core.vpg import surrogate


def _fixed_traj(rng, h=6, e=3):
    return (
        Trajectory(obs=jnp.asarray(rng.normal(size=(h, e, 4))),
                   actions=jnp.asarray(rng.integers(0, 2, size=(h, e)), jnp.int32),
                   rewards=jnp.ones((h, e)), mask=jnp.ones((h, e), bool)),
        jnp.asarray(rng.normal(size=(h, e))),
    )


def test_meta_gradients_against_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        policy = make_policy(4, "discrete", 2, hidden=(8, 8))
        phi = jnp.asarray(rng.normal(size=policy.n_params) * 0.5)
        (ta, wa), (te, we) = _fixed_traj(rng), _fixed_traj(rng)
        lr = 0.5
        loss2 = lambda p: post_adaptation_loss(p, ta, wa, te, we, lr, policy, 2)
        g2 = jax.grad(loss2)(phi)
        h = 1e-6
        for _ in range(5):
            v = jnp.asarray(rng.normal(size=phi.shape))
            fd = (loss2(phi + h * v) - loss2(phi - h * v)) / (2 * h)
            np.testing.assert_allclose(float(g2 @ v), float(fd), rtol=1e-6, atol=1e-9)

        # Order 1 is the gradient of the outer loss at the adapted parameters.
        g1 = jax.grad(lambda p: post_adaptation_loss(p, ta, wa, te, we, lr, policy, 1))(phi)
        phi_a = adapt(phi, ta, wa, lr, policy, 2)
        want = jax.grad(lambda p: -surrogate(p, te, we, policy))(phi_a)
        np.testing.assert_allclose(g1, want, rtol=1e-10, atol=1e-12)
        # And the two orders really differ (the Hessian term is not negligible here).
        assert float(jnp.linalg.norm(g2 - g1)) > 1e-3 * float(jnp.linalg.norm(g1))


def test_split_episodes_keeps_budget():
    for e in range(2, 12):
        a, b = split_episodes(e)
        assert a + b == e and a >= 1 and b >= 1


# --- The meta-gradient estimators against the exact gradient of a bandit ---------------------
# A one-step, three-armed bandit (obs = 1, rewards R), E_a = 2 adaptation and E_e = 2 evaluation
# pulls, plain reward weights ("none" baseline). The expected post-adaptation return
# J(phi) = sum_{a1, a2} pi(a1) pi(a2) sum_a pi_{phi'(a1, a2)}(a) R(a) is enumerated exactly.
R = jnp.array([1.0, 0.0, 0.5])
LR = 2.0


def _bandit_policy():
    return make_policy(1, "discrete", 3, hidden=(3,))


def _traj(actions):
    e = actions.shape[0]
    return Trajectory(obs=jnp.ones((1, e, 1)), actions=actions[None].astype(jnp.int32),
                      rewards=R[actions][None], mask=jnp.ones((1, e), bool))


def _exact_loss(phi, policy, lr=LR):
    probs = lambda p: jax.nn.softmax(policy.head(p, jnp.ones((1,))))
    pi = probs(phi)
    total = 0.0
    for a1 in range(3):
        for a2 in range(3):
            ta = _traj(jnp.array([a1, a2]))
            phi_a = adapt(phi, ta, ta.rewards, lr, policy, 2)
            total = total + pi[a1] * pi[a2] * jnp.dot(probs(phi_a), R)
    return -total


def _sample_grads(phi, policy, estimator, n, lr=LR):
    from pblrl_jax.core.methods.maml import evaluation_value, meta_gradient

    def one(key):
        k_a, k_e = jax.random.split(key)
        logits = policy.head(phi, jnp.ones((1,)))
        ta = _traj(jax.random.categorical(k_a, logits, shape=(2,)))
        phi_a = adapt(phi, ta, ta.rewards, lr, policy, 2)
        te = _traj(jax.random.categorical(k_e, policy.head(phi_a, jnp.ones((1,))), shape=(2,)))
        return meta_gradient(phi, ta, ta.rewards, te, te.rewards, lr, policy, 2, estimator,
                             evaluation_value(te, 1.0), 0.4, 1.0)

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), n))


def test_dice_estimator_is_unbiased_and_fixed_adaptation_is_not():
    policy = _bandit_policy()
    phi = jax.random.normal(jax.random.PRNGKey(0), (policy.n_params,)) * 0.8
    true = np.asarray(jax.grad(_exact_loss)(phi, policy))
    n = 40_000
    for estimator, unbiased in (("dice", True), ("fixed_adaptation", False)):
        g = np.asarray(_sample_grads(phi, policy, estimator, n), np.float64)
        mean, se = g.mean(0), g.std(0) / np.sqrt(n)
        z = (mean - true) / np.maximum(se, 1e-12)
        if unbiased:
            assert np.abs(z).max() < 4.5, (estimator, z)  # within its standard error
        else:
            assert np.abs(z).max() > 10, (estimator, z)  # the known bias, far outside it


def test_lvc_estimator_is_biased_by_the_square_of_the_step_with_less_variance_than_dice():
    """LVC (ProMP) adds to fixed_adaptation the per-step score products of the inner Hessian:
    the first-order part of DiCE's score term. At a small inner step (0.2) its mean lies within
    its standard error of the exact gradient, where fixed_adaptation's does not, and its
    per-sample variance is lower than DiCE's (baseline 0.4); at the large step of the test above
    (2.0) its O(step^2) bias shows, though it is still well below fixed_adaptation's."""
    policy = _bandit_policy()
    phi = jax.random.normal(jax.random.PRNGKey(0), (policy.n_params,)) * 0.8
    n = 40_000
    stats = {}
    for lr in (0.2, LR):
        true = np.asarray(jax.grad(_exact_loss)(phi, policy, lr))
        for estimator in ("lvc", "dice", "fixed_adaptation"):
            g = np.asarray(_sample_grads(phi, policy, estimator, n, lr), np.float64)
            mean, se = g.mean(0), g.std(0) / np.sqrt(n)
            stats[lr, estimator] = (np.abs((mean - true) / np.maximum(se, 1e-12)).max(),
                                    np.linalg.norm(mean - true), g.var(0).mean())
    z, _, var = stats[0.2, "lvc"]
    assert z < 4.5, stats  # within its standard error at a small step
    assert stats[0.2, "fixed_adaptation"][0] > 10, stats
    assert var < 0.75 * stats[0.2, "dice"][2], stats  # the point of LVC: less variance
    z, bias, _ = stats[LR, "lvc"]
    assert z > 10 and bias < 0.75 * stats[LR, "fixed_adaptation"][1], stats
    # Bias shrinks with the step's square (0.2 vs 2.0: a factor 100 in step^2; >= 10 here).
    assert stats[0.2, "lvc"][1] < 0.1 * bias, stats


def test_dice_runs_in_the_loop_and_needs_order_2():
    import pytest

    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config

    c = Config.create(method="maml", maml_estimator="dice", horizon=20, cost_episodes=2,
               finetune_episodes=2, episodes_per_update=1, N=2)
    res = experiment.run(c, n_seeds=2, n_tasks=4, chunk_size=4)
    vb = np.asarray(res.state.method.value_baseline)
    assert vb.shape == (2, 2) and (vb[:, 1] == 4).all() and np.isfinite(vb).all()
    assert res.metrics["finite"].all() and res.metrics["is_meta"][0].tolist() == [False, True] * 2
    from pblrl_jax.runs.runformat import config_mapping

    assert "maml_estimator" not in config_mapping(Config.create(method="maml"))  # old runs' identity
    with pytest.raises(ValueError, match="'dice' needs order 2"):
        Config.create(method="maml", maml_estimator="dice", maml_order=1)
    with pytest.raises(ValueError, match="maml_estimator='promp' is invalid: allowed one of"):
        Config.create(method="maml", maml_estimator="promp")
    with pytest.raises(ValueError, match="'lvc' needs order 2"):
        Config.create(method="maml", maml_estimator="lvc", maml_order=1)


def test_finetuning_alpha_never_reaches_the_meta_parameters():
    """alpha steps only the fine-tuning of phi' (an evaluation of the adapted policy): two alphas
    give the same meta-parameters and cost episodes bit for bit, and other fine-tuning returns.
    docs/RESULTS.md reads alpha's exact effect on MAML's tuning off this fact."""
    import jax

    from pblrl_jax.core.config import Config
    from pblrl_jax.runs.sweep import run_sweep

    c = Config.create(method="maml", maml_estimator="dice", horizon=20, cost_episodes=2,
               finetune_episodes=2, episodes_per_update=1, N=2)
    res = run_sweep(c, {"alpha": [0.003, 0.3]}, n_seeds=2, n_tasks=4, chunk_size=4)
    m = res.metrics
    np.testing.assert_array_equal(m["cost"][0], m["cost"][1])
    for leaf in jax.tree.leaves(res.state.method):
        np.testing.assert_array_equal(np.asarray(leaf)[0], np.asarray(leaf)[1])
    assert not np.array_equal(m["finetune_returns"][0], m["finetune_returns"][1])


def test_lvc_runs_in_the_loop_with_parallel_tasks():
    """lvc keeps no state across tasks (unlike dice's baseline), so a block of tasks may run in
    parallel; its run is finite and meta-updates every N tasks."""
    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config

    c = Config.create(method="maml", maml_estimator="lvc", horizon=20, cost_episodes=2,
               finetune_episodes=2, episodes_per_update=1, N=2, parallel_tasks=2)
    res = experiment.run(c, n_seeds=2, n_tasks=4, chunk_size=4)
    assert res.state.method.value_baseline is None
    assert res.metrics["finite"].all() and res.metrics["is_meta"][0].tolist() == [False, True] * 2
    from pblrl_jax.runs.runformat import config_mapping

    assert "maml_estimator" in config_mapping(c)  # recorded: another estimator than earlier's
