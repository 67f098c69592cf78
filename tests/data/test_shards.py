"""ArrayRecord shards: byte format, prepare -> ShardSource -> the identical examples."""
import json

import numpy as np
import pytest

from sgf_jax.data import pipeline, prepare, shards
from sgf_jax.data.sources import ShardSource, SpheresSource, make_source
from sgf_jax.data.transforms import Transform, TransformConfig


def test_serialize_round_trip_keeps_dtypes_and_shapes():
    rec = {"a": np.arange(12, dtype=np.int16).reshape(4, 3), "b": np.float32(2.5), "c": np.bool_(True),
           "d": np.int64(-7), "e": np.zeros((0, 3), np.float32), "s": "hello"}
    out = shards.deserialize(shards.serialize(rec))
    assert set(out) == set(rec)
    for k, v in rec.items():
        if k == "s":
            assert out[k] == v
        else:
            assert np.asarray(out[k]).dtype == np.asarray(v).dtype and np.shape(out[k]) == np.shape(v)
            np.testing.assert_array_equal(out[k], v)
    with pytest.raises(ValueError, match="not an sgf_jax record"):
        shards.deserialize(b"\x80\x04pickle")


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "train"
    src = SpheresSource("train", num_frames=10, width=80, height=60)
    meta = prepare.prepare(src, out, num=7, cfg=TransformConfig(min_points=8, on_empty="skip"),
                           records_per_shard=3, progress=False, meta={"split": "train"})
    return out, src, meta


def test_prepare_writes_shards_and_meta(shard_dir):
    out, _, meta = shard_dir
    assert meta["num_records"] == 7 and len(meta["shards"]) == 3 and meta["skipped"] == 0
    assert json.loads((out / "meta.json").read_text())["cube_mm"] == 200.0
    with pytest.raises(FileExistsError):
        shards.ShardWriter(out, 1)


def test_shard_source_gives_identical_examples(shard_dir):
    out, src, _ = shard_dir
    shard_src = make_source("shards", "train", path=str(out))
    assert len(shard_src) == 7 and shard_src.kind == "crop"
    np.testing.assert_array_equal(shard_src.obj_faces, src.obj_faces)
    for augment in (False, True):
        cfg = TransformConfig(pose_grid=16, augment=augment, min_points=8)
        direct = Transform(cfg, src.hand_faces, src.obj_faces, kind="frame")
        stored = Transform(cfg, shard_src.hand_faces, shard_src.obj_faces, kind="crop")
        for i in (0, 4, 6):
            a = direct(src[i], np.random.default_rng(i))
            b = stored(shard_src[i], np.random.default_rng(i))
            assert set(a) == set(b)
            for k in a:
                assert np.asarray(a[k]).dtype == np.asarray(b[k]).dtype, k
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_loader_from_shards_matches_loader_from_frames(shard_dir):
    out, src, _ = shard_dir
    cfg = TransformConfig(pose_grid=16, augment=True, min_points=8)
    dcfg = pipeline.DataConfig(source="shards", split="train", source_kwargs={"path": str(out)},
                               batch_size=7, seed=5, shard_by_process=False)
    with pipeline.make_iterator(dcfg, cfg) as it:
        from_shards = next(it)
    frames = type(src)("train", num_frames=7, width=80, height=60)
    with pipeline.make_iterator(dcfg, cfg, source=frames) as it:
        from_frames = next(it)
    for k in from_frames:
        np.testing.assert_array_equal(from_shards[k], from_frames[k], err_msg=k)
    with pytest.raises(ValueError, match="cube_mm"):
        pipeline.make_loader(dcfg, TransformConfig(pose_grid=16, cube_mm=250.0))


def test_shard_source_errors(tmp_path, shard_dir):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        ShardSource(path=str(tmp_path))
    with pytest.raises(ValueError, match="split"):
        ShardSource("test", path=str(shard_dir[0]))


def test_shards_without_the_hand_arrays_warn_for_mano(tmp_path, shard_dir, caplog):
    """Shards of a MANO dataset written before prepare kept the hand model's arrays: the network
    would take MANO's default fingertip vertices, so ShardSource says so; the spheres' stand-in
    hand has no joints to get wrong, so its shards do not."""
    import shutil
    old = tmp_path / "old"
    shutil.copytree(shard_dir[0], old)
    with caplog.at_level("WARNING", logger="sgf_jax"):
        assert ShardSource("train", path=str(old)).hand is None
    assert "prepare stored" not in caplog.text
    meta = json.loads((old / "meta.json").read_text())
    (old / "meta.json").write_text(json.dumps(dict(meta, hand_model_name="mano")))
    with caplog.at_level("WARNING", logger="sgf_jax"):
        ShardSource("train", path=str(old))
    assert f"{old}: written before prepare stored the hand model's arrays" in caplog.text


def test_prepare_cli(tmp_path):
    out = tmp_path / "cli"
    rc = prepare.main(["--source", "spheres", "--split", "val", "--num", "3", "--out", str(out),
                       "--min-points", "8", "--arg", "width=64", "--arg", "height=48"])
    assert rc == 0
    assert ShardSource("val", path=str(out)).meta["num_records"] == 3
