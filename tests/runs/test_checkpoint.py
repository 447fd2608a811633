"""orbax checkpoints of the LoopState: round trip, retention, corruption and mismatch errors."""

import glob
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pblrl_jax.runs.checkpoint import Checkpointer
from pblrl_jax.core.config import Config
from pblrl_jax.runs.errors import CheckpointError
from pblrl_jax.core.loop import make_train
from conftest import TINY_CONFIG  # noqa: E402

# A failed orbax restore leaves tensorstore callbacks that hit orbax's closed event loop; the
# CLI hides that noise (checkpoint._mute_closed_loop_noise), pytest's own hook reports it.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

TINY = TINY_CONFIG


@pytest.fixture(scope="module")
def trainer():
    return make_train(TINY)


@pytest.fixture(scope="module")
def states(trainer):
    """Three distinct states of 2 seeds (init, and init of other seed ids) without compiling a
    chunk: enough to tell restores apart."""
    return [trainer.init(jnp.arange(2) + 10 * i) for i in range(3)]


def _equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def test_round_trip_and_retention(tmp_path, trainer, states):
    ck = Checkpointer(str(tmp_path / "ck"), keep=2)
    for i, s in enumerate(states):
        ck.save(10 * (i + 1), s, {"note": i})
    ck.wait()
    assert ck.steps() == [20, 30]  # keep=2
    ck.close()
    ck = Checkpointer(str(tmp_path / "ck"), keep=2, create=False)
    target = trainer.init(jnp.arange(2))
    restored, meta = ck.restore(target)
    assert meta["tasks_done"] == 30 and meta["note"] == 2
    assert _equal(restored, states[2])
    assert restored.key.dtype == jnp.uint32  # raw key data, as in LoopState
    restored, meta = ck.restore(target, step=20)
    assert _equal(restored, states[1]) and meta["note"] == 1
    with pytest.raises(CheckpointError, match=r"no checkpoint at step 10 .*available: \[20, 30\]"):
        ck.restore(target, step=10)
    ck.close()


def test_structure_mismatch_is_an_error(tmp_path, trainer, states):
    ck = Checkpointer(str(tmp_path / "ck"))
    ck.save(4, states[0], {})
    ck.wait()
    with pytest.raises(CheckpointError, match="does not match this run's state structure"):
        ck.restore(trainer.init(jnp.arange(3)))  # 3 seeds instead of 2
    ck.close()


def test_missing_checkpoint(tmp_path, trainer):
    with pytest.raises(CheckpointError, match="no checkpoint directory"):
        Checkpointer(str(tmp_path / "nothing"), create=False)
    ck = Checkpointer(str(tmp_path / "empty"))
    with pytest.raises(CheckpointError, match="no checkpoint found"):
        ck.restore(trainer.init(jnp.arange(2)))
    ck.close()


@pytest.mark.parametrize("how", ["garbage", "bitflip", "truncate"])
def test_corrupted_checkpoint_is_reported(tmp_path, trainer, states, how):
    ck = Checkpointer(str(tmp_path / "ck"))
    ck.save(2, states[0], {})
    ck.save(4, states[1], {})
    ck.close()
    files = [f for f in glob.glob(str(tmp_path / "ck" / "4" / "state" / "**" / "*"),
                                  recursive=True)
             if os.path.isfile(f) and os.sep + "d" + os.sep in f]
    assert files
    for f in files:
        data = bytearray(open(f, "rb").read())
        if how == "garbage":
            data = bytearray(os.urandom(len(data)))
        elif how == "bitflip":
            mid = len(data) // 2
            data[mid:mid + 4] = bytes(b ^ 0xFF for b in data[mid:mid + 4])
        else:
            data = data[: len(data) // 3]
        open(f, "wb").write(bytes(data))
    ck = Checkpointer(str(tmp_path / "ck"), create=False)
    with pytest.raises(CheckpointError, match=r"/4 is corrupted.*older checkpoints "
                                              r"exist at tasks \[2\]"):
        ck.restore(trainer.init(jnp.arange(2)))
    # The older checkpoint is still good.
    ck = Checkpointer(str(tmp_path / "ck"), create=False)
    restored, _ = ck.restore(trainer.init(jnp.arange(2)), step=2)
    assert _equal(restored, states[0])
    ck.close()


def test_checkpoint_without_prior_history_restores_with_an_empty_ring(trainer, states, tmp_path):
    """A checkpoint written before PB-LRL's prior ring existed (the same state without
    `history`) restores into today's structure: every other leaf as saved, the ring empty
    (start -1, count 0), so span certificates reach back only to what is pushed after it."""
    state = states[1]
    old = state.replace(method=state.method.replace(history=None))
    ck = Checkpointer(str(tmp_path / "c"))
    ck.save(4, old, {"identity_hash": "x"})
    ck.wait()
    restored, meta = ck.restore(trainer.init(jnp.arange(2)))
    ck.close()
    assert meta["tasks_done"] == 4
    assert _equal(restored.method.replace(history=None), old.method)
    assert _equal(restored.key, old.key)
    h = restored.method.history
    assert np.all(np.asarray(h.start) == -1) and np.all(np.asarray(h.count) == 0)
    assert np.all(np.asarray(h.prior.mu) == 0)
    # A checkpoint missing any other leaf is still refused.
    bad = state.replace(method=state.method.replace(last_window=None))
    ck = Checkpointer(str(tmp_path / "d"))
    ck.save(4, bad, {"identity_hash": "x"})
    ck.wait()
    with pytest.raises(CheckpointError, match="does not match this run's state structure"):
        ck.restore(trainer.init(jnp.arange(2)))
    ck.close(quiet=True)
