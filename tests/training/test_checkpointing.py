"""Checkpointer: a state saved from host copies (the one-process default) or from jax.Arrays
restores the same, as sharded jax.Arrays for training and as numpy for inference."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.training import checkpointing
from sgf_jax.training.sharding import Sharding


def _state():
    rng = np.random.default_rng(0)
    return {"params": {"a": {"kernel": jnp.asarray(rng.normal(size=(3, 5)), jnp.float32)},
                       "b": jnp.asarray(rng.normal(size=(7,)), jnp.bfloat16)},
            "step": jnp.asarray(12, jnp.int32), "key": jax.random.PRNGKey(3)}


@pytest.mark.parametrize("host_copy", [True, False], ids=["host_copy", "jax_arrays"])
def test_saved_state_restores_exactly(tmp_path, host_copy):
    sharding = Sharding.create()
    state = jax.device_put(_state(), sharding.replicated)
    ck = checkpointing.Checkpointer(tmp_path, keep=2, host_copy=host_copy)
    assert ck.host_copy is host_copy
    ck.save(5, state, None, {"stage": "pose", "step": 5, "config": {}})
    ck.close()
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                           sharding=sharding.replicated), state)
    ck = checkpointing.Checkpointer(tmp_path, keep=2)
    assert ck.steps() == [5] and ck.read_meta(5)["stage"] == "pose"
    restored = ck.restore(5, abstract, None)
    ck.close()
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(state), jax.tree.leaves(restored)):
        assert isinstance(y, jax.Array) and y.sharding == sharding.replicated, path
        assert y.dtype == x.dtype and np.array_equal(np.asarray(y), np.asarray(x)), path
    _, meta, raw, _ = checkpointing.restore_raw(tmp_path)  # inference: numpy, any device count
    assert meta["step"] == 5
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(raw)):
        assert isinstance(y, np.ndarray) and np.array_equal(y, np.asarray(x))


def test_host_copy_is_the_one_process_default(tmp_path):
    assert jax.process_count() == 1
    assert checkpointing.Checkpointer(tmp_path).host_copy is True
