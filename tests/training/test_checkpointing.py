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


def test_a_step_with_no_checkpoint_is_named_with_the_finished_ones(tmp_path):
    """evaluate / export --step N where no checkpoint N was finished: the steps there are listed
    (orbax's own error only said that N was not found)."""
    ck = checkpointing.Checkpointer(tmp_path, keep=3)
    for step in (2, 4):
        ck.save(step, _state(), None, {"stage": "pose", "step": step, "config": {}})
    ck.close()
    with pytest.raises(FileNotFoundError, match=r"no finished checkpoint at step 3 \(the finished "
                                                r"ones: 2, 4\)"):
        checkpointing.restore_raw(tmp_path, 3)
    assert checkpointing.restore_raw(tmp_path, 2)[0] == 2 and checkpointing.restore_raw(tmp_path)[0] == 4


def test_host_copy_is_the_one_process_default(tmp_path):
    assert jax.process_count() == 1
    assert checkpointing.Checkpointer(tmp_path).host_copy is True


def test_a_data_position_other_settings_cannot_take_up_is_named(tmp_path):
    """A checkpoint's data item holds each process's grain position: data_mismatch names what a
    run with other settings could not resume from it (the worker count, the seed, the split's
    size and source, the process count), and nothing when the settings are the run's."""
    import shutil

    from sgf_jax.data import pipeline
    from sgf_jax.data.transforms import TransformConfig

    tcfg = TransformConfig(pose_grid=16, min_points=8)

    def loader(**kw):
        return pipeline.make_loader(pipeline.DataConfig(**{
            "source": "spheres", "split": "train", "batch_size": 4, "seed": 3,
            "source_kwargs": {"num_frames": 12, "width": 64, "height": 48}, **kw}), tcfg)

    it = iter(loader())
    next(it)
    ck = checkpointing.Checkpointer(tmp_path)
    ck.save(1, {"step": np.int32(1)}, it, {"stage": "pose", "step": 1, "config": {}})
    ck.wait()
    it.close()

    def differs(**kw):
        with iter(loader(**kw)) as other:
            return ck.data_mismatch(1, other)

    assert differs() == []
    assert differs(seed=4) == ["sampler: seed 3 -> 4"]
    assert differs(num_workers=2) == ["worker processes: saved 0, this run 2"]
    more = differs(source_kwargs={"num_frames": 16, "width": 64, "height": 48})
    assert more[0] == "sampler: num_records 12 -> 16" and more[1].startswith("source: saved SpheresSource(")
    data = tmp_path / "checkpoints" / "1" / "data"
    shutil.move(data / "process_0-of-1.json", data / "process_0-of-2.json")  # as 2 processes save
    (data / "process_1-of-2.json").write_text("{}")
    assert differs() == ["processes: saved by 2, this run has 1"]
    ck.close()
