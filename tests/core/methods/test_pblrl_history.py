"""PB-LRL's ring of window-start priors (`prior_history`): its length, resizing it on restore,
and its place outside a run's identity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pblrl_jax.runs import runformat
from pblrl_jax.runs.checkpoint import Checkpointer
from pblrl_jax.core.config import Config, traced
from pblrl_jax.core.loop import make_train
from pblrl_jax.core.methods.pblrl import resize_history

SMALL = dict(horizon=20, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=1)


def _pushes(r: int, writes: list) -> tuple[np.ndarray, int]:
    """A ring of length r after writing `writes` (entry values) in order, slot = count mod r,
    as `history_push` does; -1 where empty. (ring, count)"""
    ring = np.full(r, -1)
    for c, v in enumerate(writes):
        ring[c % r] = v
    return ring, len(writes)


@pytest.mark.parametrize("r_old,r_new,n", [(5, 9, 3), (5, 9, 12), (9, 5, 12), (9, 4, 7),
                                           (5, 5, 11), (3, 7, 0), (21, 41, 40)])
def test_resize_keeps_the_newest_entries_where_pushes_would_have_put_them(r_old, r_new, n):
    """Against a plain simulation of the ring: resizing a ring of r_old after n writes gives
    the ring of r_new after the same writes, except that entries the old ring had already
    overwritten stay empty."""
    writes = list(range(100, 100 + n))
    old, count = _pushes(r_old, writes)
    full, _ = _pushes(r_new, writes)
    want = np.where(np.isin(full, writes[-r_old:]), full, -1)
    # Two seeds (one written n, one n // 2 times) and a d = 3 payload that carries the value.
    old2, count2 = _pushes(r_old, writes[: n // 2])
    full2, _ = _pushes(r_new, writes[: n // 2])
    want2 = np.where(np.isin(full2, writes[: n // 2][-r_old:]), full2, -1)
    starts = np.stack([old, old2]).astype(np.int32)
    leaves = {".method.history.start": starts,
              ".method.history.prior.mu": np.repeat(starts[..., None], 3, -1).astype(np.float32),
              ".method.history.count": np.array([count, count2], np.int32)}
    out = resize_history(leaves, r_new)
    wants = np.stack([want, want2])
    np.testing.assert_array_equal(out[".method.history.start"], wants)
    mu = out[".method.history.prior.mu"]
    assert mu.shape == (2, r_new, 3) and mu.dtype == np.float32
    np.testing.assert_array_equal(mu[..., 0], np.where(wants >= 0, wants, 0))
    np.testing.assert_array_equal(out[".method.history.count"], [count, count2])


def test_prior_history_sets_the_ring_and_stays_out_of_the_identity():
    c = Config.create(prior_history=41)
    assert c.options.prior_history == 41
    tr = make_train(Config.create(prior_history=4, **SMALL))
    assert tr.init(jnp.arange(2)).method.history.start.shape == (2, 4)
    spec = lambda cfg: runformat.RunSpec(config=cfg, seeds=10, tasks=2000, chunk=50,
                                         checkpoint_every=50, keep=3)
    assert spec(c).identity_hash() == spec(Config()).identity_hash()
    assert spec(c).to_dict()["prior_history"] == 41  # config.yaml keeps it
    assert "prior_history" not in spec(Config.create()).to_dict()  # older files stay as they were
    for bad in (1, 2.5, "x"):
        with pytest.raises(ValueError, match=f"prior_history={bad!r} is invalid: allowed an "
                                             "integer >= 2"):
            Config.create(prior_history=bad)


def test_a_resume_with_a_longer_ring_is_bit_identical_and_keeps_what_it_had(tmp_path):
    """3 tasks with a ring of 2, checkpointed, restored into a ring of 5 and run 4 more tasks:
    every leaf but the ring equals a 7-task run with a ring of 5 from the start, and the ring
    holds what that run's holds except the entry the short ring had dropped."""
    short, long_ = (make_train(Config.create(prior_history=r, **SMALL)) for r in (2, 5))
    c = traced(Config(**SMALL))
    s3, _ = short.run_chunk(short.init(jnp.arange(2)), c, 3)
    ck = Checkpointer(str(tmp_path / "ck"))
    ck.save(3, s3, {"identity_hash": "x"})
    ck.wait()
    resumed, _ = ck.restore(long_.init(jnp.arange(2)))
    ck.close()
    resumed, _ = long_.run_chunk(resumed, c, 4)
    ref, _ = long_.run_chunk(long_.init(jnp.arange(2)), c, 7)
    strip = lambda s: s.replace(method=s.method.replace(history=None))
    for a, b in zip(jax.tree.leaves(strip(resumed)), jax.tree.leaves(strip(ref))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    h, g = resumed.method.history, ref.method.history
    np.testing.assert_array_equal(h.count, g.count)  # 1 initial + 7 meta updates (N = 1)
    # The 5-ring of the reference holds writes 3..7 (starts 3..7); the short ring at task 3
    # held writes 2, 3 (starts 2, 3), so write 3 (start 3) survives and all later ones.
    assert sorted(np.asarray(g.start[0]).tolist()) == [3, 4, 5, 6, 7]
    assert sorted(np.asarray(h.start[0]).tolist()) == [3, 4, 5, 6, 7]
    np.testing.assert_array_equal(np.asarray(h.prior.mu), np.asarray(g.prior.mu))
    # From the checkpoint alone, before any new push: starts 2 and 3 kept, 0 and 1 dropped.
    again = Checkpointer(str(tmp_path / "ck"), create=False)
    r5, _ = again.restore(long_.init(jnp.arange(2)))
    again.close()
    assert sorted(np.asarray(r5.method.history.start[0]).tolist()) == [-1, -1, -1, 2, 3]
