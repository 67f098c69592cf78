"""ArrayRecord shards: byte format, prepare -> ShardSource -> the identical examples."""
import json
import re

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


def test_a_position_saved_on_shards_is_taken_up_where_they_were_copied(tmp_path, shard_dir, caplog):
    """The same shards in another folder (a job's node-local scratch): the saved data position
    is taken up there (the source's location is not what it is: pipeline.source_identity), the
    next batches as if nothing had moved, saying so; shards of another length, or as many
    other records (ShardSource.fingerprint), are refused."""
    import shutil

    out, _, _ = shard_dir
    cfg = TransformConfig(pose_grid=16, augment=True, min_points=8)

    def make(path, batch=2):
        return pipeline.make_iterator(pipeline.DataConfig(
            source="shards", split="train", source_kwargs={"path": str(path)}, batch_size=batch,
            seed=5, shard_by_process=False), cfg)

    with make(out) as it:
        next(it)
        state = it.get_state()
        want = [next(it) for _ in range(4)]  # across the end of the 7-record epoch
    copy = shutil.copytree(out, tmp_path / "scratch" / "job-2" / "train")
    with make(copy) as it, caplog.at_level("INFO", logger="sgf_jax"):
        assert it.state_mismatch(state) == []
        it.set_state(state)
        got = [next(it) for _ in range(4)]
    assert "the data source moved" in caplog.text and str(copy) in caplog.text
    for a, b in zip(want, got):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)

    shorter = tmp_path / "shorter"
    prepare.prepare(SpheresSource("train", num_frames=10, width=80, height=60), shorter, num=6,
                    cfg=TransformConfig(min_points=8, on_empty="skip"), records_per_shard=3,
                    progress=False, meta={"split": "train"})
    with make(shorter) as it:
        assert [m.split(":")[0] for m in it.state_mismatch(state)] == ["sampler", "source"]
        with pytest.raises(ValueError, match="cannot be taken up here: sampler: num_records 7 -> 6"):
            it.set_state(state)
    other = tmp_path / "other"  # 7 records too, of other frames
    prepare.prepare(SpheresSource("train", num_frames=10, seed=1, width=80, height=60), other,
                    num=7, cfg=TransformConfig(min_points=8, on_empty="skip"),
                    records_per_shard=3, progress=False, meta={"split": "train"})
    with make(other) as it:
        [problem] = it.state_mismatch(state)
        assert problem.startswith(f"source: ShardSource(path={str(other)!r}, num_records=7) holds "
                                  f"other records than the saved") and "fingerprint" in problem
        with pytest.raises(ValueError, match="holds other records"):
            it.set_state(state)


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


def test_prepare_flags_out_of_range_are_named_before_any_file(tmp_path, capsys):
    """Each ended in a traceback (a ZeroDivisionError for --records-per-shard 0, grain's worker
    count, the constructor's TypeError for an unknown --arg) or ran (--min-points -1); now one
    line naming the flag or setting, exit 2, and no folder."""
    out = tmp_path / "out"
    argv = ["--source", "spheres", "--split", "val", "--out", str(out), "--arg", "width=64",
            "--arg", "height=48"]
    for flags, message in [
            (["--num", "0"], "argument --num: expected an integer >= 1, got 0"),
            (["--records-per-shard", "0"], "argument --records-per-shard: expected an integer >= 1, got 0"),
            (["--num-workers", "-1"], "argument --num-workers: expected an integer >= 0, got -1"),
            (["--min-points", "-1"], "argument --min-points: expected an integer >= 0, got -1"),
            (["--cube-mm", "-5"], "argument --cube-mm: expected a number > 0, got -5")]:
        with pytest.raises(SystemExit) as exit_:
            prepare.main(argv + flags)
        assert exit_.value.code == 2 and message in capsys.readouterr().err, flags
    with pytest.raises(SystemExit) as exit_:
        prepare.main(argv + ["--arg", "hieght=48"])
    assert exit_.value.code == ("error: data source 'spheres': no setting 'hieght'; its settings: "
                                "num_frames, seed, width, height, hand_level")
    assert prepare.main(argv + ["--num", "5000"]) == 2
    assert capsys.readouterr().err.strip() == "error: --num 5000: the source has 1000 frames in split 'val'"
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    argv[argv.index("--out") + 1] = str(a_file / "val")
    assert prepare.main(argv) == 2
    assert capsys.readouterr().err.strip() == f"error: --out {a_file / 'val'}: {a_file} is a file, not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_a_prepare_that_keeps_no_frame_says_why_and_writes_no_meta(tmp_path, capsys):
    """Every crop under --min-points: one line naming the counts and what to change, exit 1, and
    no meta.json (which would mark an empty folder complete; before, it was written and then
    refused as 'lists no shards'); the same command with a sane --min-points then writes it."""
    out = tmp_path / "none"
    argv = ["--source", "spheres", "--split", "val", "--num", "3", "--out", str(out),
            "--arg", "width=64", "--arg", "height=48"]
    assert prepare.main(argv + ["--min-points", "1000000"]) == 1
    err = capsys.readouterr().err.splitlines()[-1]  # after the progress bar
    assert err.startswith(f"error: prepare {out}: none of the 3 frames gave a record: 3 frames "
                          f"skipped: 3 with fewer than 1000000 points in the crop; nothing was written")
    assert not (out / "meta.json").exists() and not (out / shards.PROGRESS).exists()
    assert prepare.main(argv + ["--min-points", "8"]) == 0
    assert "3 records in 1 shards" in capsys.readouterr().out
    counts = {"skipped": 5, "empty_crops": 2, "few_point_frames": 1}
    assert prepare.skipped_summary(counts, 64) == (
        "5 frames skipped: 2 with fewer than 64 points in the crop, 3 unreadable or incomplete (the "
        "dataset's bad frames, in the warnings above), 1 kept with fewer than 64 points")


def test_prepare_from_a_config_writes_the_frames_that_config_trains_on(tmp_path):
    """`prepare --config C --split S` crops the frames `python -m sgf_jax.train --config C` would
    read (the task's source settings, data.cube_mm), records the config in meta.json, and refuses
    a config of shards, a source beside a config, and an unknown key, in one line each."""
    from sgf_jax import config as config_lib
    from sgf_jax.data.transforms import crop_frame
    from sgf_jax.training import task

    overrides = ["--config.data.source=spheres", "--config.data.image_width=64",
                 "--config.data.image_height=48", "--config.data.num_val=5",
                 "--config.data.cube_mm=250"]
    out = tmp_path / "root" / "val"
    assert prepare.main(["--split", "val", "--out", str(out), "--min-points", "8", *overrides]) == 0
    config = config_lib.apply_overrides(config_lib.load_config(), overrides)
    frames = make_source("spheres", "val", **task.source_kwargs(config, "val"))
    stored = ShardSource("val", path=str(out))
    assert len(stored) == len(frames) == 5
    assert stored.meta["config"] == config_lib.DEFAULT_CONFIG and stored.cube_mm == 250.0
    assert stored.meta["config_overrides"] == overrides
    want = crop_frame(frames[3], TransformConfig(cube_mm=250.0, min_points=8))
    for k, v in want.items():
        np.testing.assert_array_equal(stored[3][k], v, err_msg=k)

    for args, message in [
            (["--config.data.source=shards"], "error: data.source=shards: prepare reads a frame source"),
            (["--config.data.nope=1"], "error: unknown config key 'data.nope'"),
            (["--source", "shards", "--arg", f"path={out}", "--split", "val"],
             "error: --source shards: prepare reads a frame source")]:
        with pytest.raises(SystemExit) as exit_:
            prepare.main(["--out", str(tmp_path / "no"), *args])
        assert str(exit_.value.code).startswith(message), exit_.value.code
    for args in (["--source", "spheres", "--config", "configs/synth.py"],
                 ["--source", "spheres", "--config.data.cube_mm=250"], ["--cube-mm", "250"]):
        with pytest.raises(SystemExit) as exit_:
            prepare.main(["--out", str(tmp_path / "no"), *args])
        assert exit_.value.code == 2  # argparse's usage error
    assert not (tmp_path / "no").exists()


def test_crops_kept_by_prepare_follow_the_readers_on_empty(tmp_path):
    """`prepare --on-empty keep` writes every frame, the too-empty ones flagged and counted; a
    reader then treats those as a frame source would under its own on_empty: skipped (training's
    default), an error, or an example (evaluation shards: every frame gets a prediction)."""
    from sgf_jax.data.transforms import EmptyCropError

    src = SpheresSource("val", num_frames=3, width=64, height=48)
    meta = prepare.prepare(src, tmp_path / "val", cfg=TransformConfig(min_points=10**6, on_empty="keep"),
                           progress=False, meta={"split": "val"})
    assert meta["num_records"] == 3 and meta["few_point_frames"] == 3 and meta["on_empty"] == "keep"
    stored = ShardSource("val", path=str(tmp_path / "val"))
    reader = lambda on_empty: Transform(TransformConfig(pose_grid=16, on_empty=on_empty),
                                        stored.hand_faces, stored.obj_faces, kind="crop")
    kept = reader("keep")(stored[1])
    direct = Transform(TransformConfig(pose_grid=16, min_points=10**6, on_empty="keep"),
                       src.hand_faces, src.obj_faces)(src[1])
    for k in direct:
        np.testing.assert_array_equal(kept[k], direct[k], err_msg=k)
    assert "_skipped" in reader("skip")(stored[1])
    with pytest.raises(EmptyCropError, match="kept by prepare --on-empty keep"):
        reader("raise")(stored[1])
    dcfg = pipeline.DataConfig(source="shards", split="val", source_kwargs={"path": str(tmp_path / "val")},
                               batch_size=1, shuffle=False, num_epochs=1, shard_by_process=False)
    with pipeline.make_iterator(dcfg, TransformConfig(pose_grid=16, on_empty="skip")) as it:
        assert list(it) == [] and it.stats["skipped"] == 3


def test_prepare_on_a_full_disk_says_so_in_one_line_and_writes_no_meta(tmp_path):
    """A real write error (EFBIG under RLIMIT_FSIZE in a child process; a full disk's ENOSPC
    takes the same way): exit status 1, one line naming the folder, the shard, the reason and the
    room the records need; no meta.json, so nothing reads the part written, and the same command
    then writes the whole split."""
    import subprocess
    import sys

    out = tmp_path / "shards"
    args = ["--source", "spheres", "--split", "val", "--num", "6", "--out", str(out), "--records-per-shard", "2",
            "--min-points", "8", "--arg", "width=64", "--arg", "height=48"]
    child = ("import resource, signal, sys\n"
             "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"  # the write fails instead of killing
             "resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))\n"
             "from sgf_jax.data import prepare\n"
             f"sys.exit(prepare.main({args!r}))\n")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr[-3000:]
    lines = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert re.match(rf"error: the shards could not be written in {re.escape(str(out))}: File too large "
                    rf"\(data-00000-of-00003\.array_record\) after \d records(; the 6 records take about \d+ MiB)?\. "
                    rf"The folder has no meta\.json", lines[0]), lines[0]
    assert not (out / "meta.json").exists()
    assert prepare.main(args) == 0 and shards.read_meta(out)[0]["num_records"] == 6


class _Interrupted(Exception):
    pass


class _Watched:
    """A source that records the frames read and raises at frame ``stop_at`` (as a kill there)."""

    def __init__(self, source, stop_at=None):
        self.source, self.stop_at, self.read = source, stop_at, []

    def __len__(self):
        return len(self.source)

    def __getitem__(self, index):
        if index == self.stop_at:
            raise _Interrupted(f"stopped at frame {index}")
        self.read.append(int(index))
        return self.source[index]

    def __getattr__(self, name):  # kind, hand_faces, obj_faces, ...
        return getattr(self.source, name)


def _records(folder):
    meta, _, paths = shards.read_meta(folder)
    src = ShardSource("train", path=str(folder))
    return meta, [shards.serialize(src[i]) for i in range(len(src))]


def test_a_stopped_prepare_goes_on_after_its_last_complete_shard(tmp_path, shard_dir):
    """Stopped at frame 5 (shards of 3: shard 0 complete, shard 1 not), the same prepare again
    reads frames 3-6 only and the folder's records and counts equal an uninterrupted prepare's
    (shard_dir); with other settings a part-written folder is refused, naming them."""
    ref_out, src, ref_meta = shard_dir
    cfg = TransformConfig(min_points=8, on_empty="skip")
    out = tmp_path / "train"
    with pytest.raises(Exception, match="stopped at frame 5"):
        prepare.prepare(_Watched(src, stop_at=5), out, num=7, cfg=cfg, records_per_shard=3,
                        progress=False, meta={"split": "train"})
    saved = json.loads((out / shards.PROGRESS).read_text())
    assert (saved["frames_read"], saved["shards_done"]) == (3, 1) and not (out / "meta.json").exists()
    with pytest.raises(shards.PrepareMismatchError, match=r"\(crop\.min_points, records_per_shard differ\)"):
        prepare.prepare(src, out, num=7, cfg=TransformConfig(min_points=9, on_empty="skip"),
                        records_per_shard=2, progress=False, meta={"split": "train"})
    watched = _Watched(src)
    meta = prepare.prepare(watched, out, num=7, cfg=cfg, records_per_shard=3, progress=False,
                           meta={"split": "train"})
    assert watched.read == [3, 4, 5, 6]
    assert not (out / shards.PROGRESS).exists()
    got, want = _records(out), _records(ref_out)
    assert got[1] == want[1]  # every record, byte for byte
    assert meta == ref_meta and got[0] == want[0]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in ref_out.iterdir())
