"""The grain pipeline: determinism across worker counts, exact resume, sharding, skip counting,
and the device-side expansion."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.data import pipeline
from sgf_jax.data.device import expand_batch
from sgf_jax.data.sources import SpheresSource
from sgf_jax.data.transforms import TransformConfig
from sgf_jax.geometry import heatmaps, voxels

# these tests count /dev/shm segments, so under `pytest -n` they run one after another in one worker
# (no other test starts grain workers)
pytestmark = pytest.mark.xdist_group("grain_workers")

TCFG = TransformConfig(pose_grid=16, augment=True, min_points=8)


def _cfg(**kw):
    base = dict(source="spheres", split="train", source_kwargs=dict(num_frames=12, width=64, height=48),
                batch_size=4, seed=3, shard_by_process=False)
    return pipeline.DataConfig(**dict(base, **kw))


def _equal(a, b):
    return set(a) == set(b) and all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)


def _examples(batches):
    """The examples of a list of batches, keyed by (frame id, V_D bytes): one key per example."""
    out = {}
    for b in batches:
        for i in range(len(b["frame_id"])):
            ex = {k: v[i] for k, v in b.items()}
            out[(int(ex["frame_id"]), ex["vd_pose"].tobytes())] = ex
    return out


def _shm_segments() -> set[str]:
    """multiprocessing.shared_memory's segments (grain's batches): 'psm_*', not the 'sem.*'
    semaphores that any multiprocessing program on the machine keeps there."""
    names = os.listdir("/dev/shm") if os.path.isdir("/dev/shm") else []
    return {n for n in names if n.startswith("psm_")}


def _left_in_shm(before: set[str], wait_s: float = 15.0) -> set[str]:
    """/dev/shm entries that were not there before and are still there after up to wait_s. Names
    do not say which process made them, and another process on the machine that uses grain or
    multiprocessing holds its own for a while (two copies of the test below run at once: one
    failed before this wait); what this process leaked stays."""
    import gc
    import time
    deadline = time.monotonic() + wait_s
    while (new := _shm_segments() - before) and time.monotonic() < deadline:
        gc.collect()
        time.sleep(0.25)
    return new


def test_same_examples_with_0_and_2_workers():
    """Each example depends only on (seed, record position): the same examples with 0 and 2
    workers (the workers batch their own records, so which batch holds an example differs).
    Closing the iterator releases every shared-memory batch of the workers (none is left for
    multiprocessing's resource tracker to report as leaked at exit)."""
    with pipeline.make_iterator(_cfg(num_workers=0), TCFG) as it0:
        ref = [next(it0) for _ in range(6)]  # 2 epochs (12 records, batch 4)
    before = _shm_segments()
    with pipeline.make_iterator(_cfg(num_workers=2), TCFG) as it2:
        got = [next(it2) for _ in range(6)]
        assert not any(type(v) is not np.ndarray for v in got[-1].values())  # plain arrays
    assert not _left_in_shm(before)
    a, b = _examples(ref), _examples(got)
    assert len(a) == 24 and set(a) == set(b)
    for key in a:
        assert _equal(a[key], b[key])
    assert not np.array_equal(ref[0]["frame_id"], ref[3]["frame_id"])  # reshuffled per epoch


_ONE_PASS_WITH_WORKERS = """
from sgf_jax.data import pipeline, prepare
from sgf_jax.data.sources import SpheresSource
from sgf_jax.data.transforms import TransformConfig
if __name__ == "__main__":
    tcfg = TransformConfig(pose_grid=16, min_points=8)
    kwargs = {{"num_frames": 20, "width": 64, "height": 48}}
    cfg = pipeline.DataConfig(source="spheres", split="val", source_kwargs=kwargs, batch_size=2,
                              shuffle=False, num_epochs=1, num_workers=2, shard_by_process=False)
    with pipeline.make_iterator(cfg, tcfg) as it:
        print("batches", sum(1 for _ in it))
    prepare.prepare(SpheresSource("val", **kwargs), {out!r}, cfg=tcfg, num_workers=2,
                    progress=False, meta={{"split": "val"}})  # last: nothing runs after it
"""


def test_reads_to_the_end_with_workers_leave_no_shared_memory_at_exit(tmp_path):
    """A one-pass read with workers (validation, evaluation, prepare) read to its end and closed:
    the process exits without multiprocessing's resource tracker finding shared memory to report
    (grain keeps the workers' last outputs in reference cycles; 12 and 38 segments were reported
    in every run before the iterators' close collected them; one in-flight segment of grain's
    was reported in one of more than 30 runs since, so one clean exit in two runs is asked)."""
    import subprocess
    import sys
    reports = []
    for attempt in range(2):  # a rare in-flight segment of grain's workers (1 in a CI run) is not
        out = tmp_path / f"val{attempt}"  # ours; what this guards against was in every run
        res = subprocess.run([sys.executable, "-c", _ONE_PASS_WITH_WORKERS.format(out=str(out))],
                             capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
        assert res.returncode == 0, res.stderr
        assert "batches 10" in res.stdout
        if "leaked shared_memory" not in res.stderr:
            return
        reports.append(res.stderr)
    raise AssertionError("both runs left shared memory at exit:\n" + "\n".join(reports))


_KILLED_WITH_WORKERS = """
import multiprocessing, sys, time
from sgf_jax.data import pipeline
from sgf_jax.data.transforms import TransformConfig
if __name__ == "__main__":
    cfg = pipeline.DataConfig(source="spheres", split="train", batch_size=2, num_workers=2,
                              source_kwargs={"num_frames": 40, "width": 64, "height": 48},
                              shard_by_process=False)
    it = pipeline.make_iterator(cfg, TransformConfig(pose_grid=16, min_points=8))
    for _ in range(20):  # both workers started (grain starts them as it interleaves)
        next(it)
        if len(multiprocessing.active_children()) == 2:
            break
    print("WORKERS", *[p.pid for p in multiprocessing.active_children()], flush=True)
    time.sleep(600)  # killed here, workers busy filling their buffers
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except OSError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")
def test_workers_end_when_their_process_is_killed():
    """SIGKILL of a process reading with workers: its grain workers end too, within seconds, and
    say why (they used to wait on their queues for good, ~390 MB each, holding the resource
    tracker open so the shared memory was not cleaned up either)."""
    import signal
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WITH_WORKERS], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    try:
        line = proc.stdout.readline()
        workers = [int(p) for p in line.split()[1:]]
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert line.startswith("WORKERS"), (line, proc.stderr.read())
    assert len(workers) == 2, line
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [p for p in workers if _alive(p)]
    for p in left:  # not left running for the rest of the suite
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed process"
    err = proc.stderr.read()  # EOF: the workers (and the resource tracker) closed it
    assert err.count("its parent (pid") == 2, err[-3000:]


def test_restored_iterator_yields_same_next_batch():
    with pipeline.make_iterator(_cfg(), TCFG) as it:
        next(it)
        state = it.get_state()
        expect = [next(it), next(it)]
    with pipeline.make_iterator(_cfg(), TCFG) as fresh:
        fresh.set_state(state)
        assert _equal(next(fresh), expect[0]) and _equal(next(fresh), expect[1])
        assert fresh.stats["examples"] == 12


class _NoRepr:
    """A source without __repr__ (object's repr holds an address): resume must still work."""
    kind = "frame"

    def __init__(self):
        self.inner = SpheresSource("train", num_frames=12, width=64, height=48)
        self.hand_faces, self.obj_faces = self.inner.hand_faces, self.inner.obj_faces

    def __len__(self):
        return len(self.inner)

    def __getitem__(self, i):
        return self.inner[i]


def test_resume_with_a_source_without_repr():
    with pipeline.make_iterator(_cfg(), TCFG, source=_NoRepr()) as it:
        next(it)
        state = it.get_state()
        expect = next(it)
    with pipeline.make_iterator(_cfg(), TCFG, source=_NoRepr()) as fresh:
        fresh.set_state(state)
        assert _equal(next(fresh), expect)


def test_shards_by_process_are_disjoint_and_cover():
    ids = []
    for index in range(2):
        loader = pipeline.make_loader(_cfg(num_epochs=1, shuffle=False, drop_remainder=False),
                                      TCFG, shard=(index, 2))
        assert loader.host_batch == 2
        ids.append(np.concatenate([b["frame_id"] for b in loader]))
    assert not set(ids[0]) & set(ids[1])
    assert sorted(np.concatenate(ids)) == list(range(12))
    with pytest.raises(ValueError, match="divisible"):
        pipeline.make_loader(_cfg(batch_size=3), TCFG, shard=(0, 2))


class _SomeEmpty(SpheresSource):
    """Every third frame's reference point is far from anything -> an empty crop."""

    def __getitem__(self, index):
        frame = super().__getitem__(index)
        if index % 3 == 0:
            frame["center"] = np.array([9000.0, 0.0, 500.0], np.float32)
        return frame


def test_empty_crops_skipped_and_counted_or_raise():
    src = _SomeEmpty("train", num_frames=12, width=64, height=48)
    cfg = _cfg(num_epochs=1, shuffle=False, drop_remainder=False)
    skip = TransformConfig(pose_grid=16, on_empty="skip", min_points=8)
    with pipeline.make_iterator(cfg, skip, source=src) as it:
        batches = list(it)
        assert [len(b["frame_id"]) for b in batches] == [4, 4]
        assert it.stats["skipped"] == 4 and it.stats["examples"] == 8
        assert all(i % 3 for b in batches for i in b["frame_id"])
        assert "4 frames skipped" in pipeline.skipped_summary(it)
    with pipeline.make_iterator(cfg, TransformConfig(pose_grid=16, min_points=8), source=src) as it:
        with pytest.raises(Exception, match="min_points"):
            next(it)
    keep = TransformConfig(pose_grid=16, on_empty="keep", min_points=8)  # every frame predicted
    with pipeline.make_iterator(cfg, keep, source=src) as it:
        batches = list(it)
        assert sorted(int(i) for b in batches for i in b["frame_id"]) == list(range(12))
        assert it.stats["skipped"] == 0 and it.stats["few_point_frames"] == 4
        assert "4 frames kept with fewer than min_points" in pipeline.skipped_summary(it)
        state = json.loads(it.get_state())
    del state["stats"]["few_point_frames"]  # an iterator state saved before the counter existed
    with pipeline.make_iterator(cfg, keep, source=src) as it:
        it.set_state(json.dumps(state).encode())
        assert it.stats["few_point_frames"] == 0


def test_expand_batch_matches_numpy_dense():
    with pipeline.make_iterator(_cfg(), TCFG) as it:
        batch = next(it)
    G, g = 16, 8
    out = jax.jit(expand_batch, static_argnums=(1, 2))(batch, G, g)
    assert out["vd_pose"].shape == (4, G, G, G, 1) and out["vd_pose"].dtype == jnp.float32
    assert out["vox"].shape == (4, g, g, g, 2)
    for b in range(4):
        ref_hand = heatmaps.dense_heatmaps(batch["joints"][b], g)
        np.testing.assert_allclose(out["hm_hand"][b], ref_hand, atol=1e-6)
        np.testing.assert_allclose(out["hm_obj"][b], heatmaps.dense_heatmaps(batch["corners"][b], g), atol=1e-6)
        np.testing.assert_array_equal(out["vd_pose"][b, ..., 0], voxels.unpack_bits(batch["vd_pose"][b], G))
        np.testing.assert_array_equal(out["vox"][b, ..., 1], voxels.unpack_bits(batch["vox_obj"][b], g))
    with pytest.raises(ValueError, match="vd_pose"):
        expand_batch(batch, 32, 16)


def test_orbax_checkpoint_manager_round_trip(tmp_path):
    """The recipe in docs/data.md: train state + iterator in one CheckpointManager."""
    import grain.python as grain
    import orbax.checkpoint as ocp
    mngr = ocp.CheckpointManager(tmp_path / "ckpt", options=ocp.CheckpointManagerOptions(max_to_keep=2),
                                 item_handlers={"state": ocp.StandardCheckpointHandler(),
                                                "data": grain.PyGrainCheckpointHandler()})
    with pipeline.make_iterator(_cfg(), TCFG) as it:
        next(it)
        mngr.save(1, args=ocp.args.Composite(state=ocp.args.StandardSave({"w": np.arange(3.0)}),
                                             data=grain.PyGrainCheckpointSave(it)))
        mngr.wait_until_finished()
        expect = next(it)
    with pipeline.make_iterator(_cfg(), TCFG) as fresh:
        got = mngr.restore(1, args=ocp.args.Composite(state=ocp.args.StandardRestore({"w": np.zeros(3)}),
                                                      data=grain.PyGrainCheckpointRestore(fresh)))
        np.testing.assert_array_equal(got["state"]["w"], np.arange(3.0))
        assert _equal(next(fresh), expect) and fresh.stats["examples"] == 8


class _SomeUnreadable(_SomeEmpty):
    """Besides _SomeEmpty's empty crops, every fourth frame is unreadable, through the datasets'
    bad-frame policy (bad_frames.BadFrames, which warns about each)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        from sgf_jax.data.bad_frames import BadFrames
        self.bad = BadFrames("unreadable")

    def __getitem__(self, index):
        from sgf_jax.data.bad_frames import BadFrameError

        def read():
            if index % 4 == 1:
                raise BadFrameError(f"frame {index}: truncated file", "truncated")
            return super(_SomeUnreadable, self).__getitem__(index)
        return self.bad.guard(read, index)


@pytest.mark.parametrize("workers", [0, 2])
def test_each_skipped_frame_is_warned_about_once(caplog, workers):
    """A dataset's bad frame is warned about by its source (naming the frame and the file), an
    empty crop by the loader: one warning each, not the source's and then the loader's too (with
    workers, the sources' warnings are the workers' own, not in this process's log)."""
    import logging
    src = _SomeUnreadable("train", num_frames=12, width=64, height=48)
    cfg = _cfg(num_epochs=1, shuffle=False, drop_remainder=False, num_workers=workers)
    skip = TransformConfig(pose_grid=16, on_empty="skip", min_points=8)
    with caplog.at_level(logging.WARNING), pipeline.make_iterator(cfg, skip, source=src) as it:
        list(it)
        assert it.stats["skipped"] == 6  # frames 1, 5, 9 unreadable; 0, 3, 6 empty (9 is both: read first)
    bad = [r.getMessage() for r in caplog.records if "truncated" in r.getMessage()]
    empty = [r.getMessage() for r in caplog.records if "points in the" in r.getMessage()]
    assert len(bad) == (0 if workers else 3), bad
    assert all(m.startswith("unreadable: skipping frame") for m in bad), bad
    assert len(empty) == 3 and all(m.startswith("skipped frame (") for m in empty), empty


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_inside_a_worker_batch_after_skips(workers):
    """Skipped rows make a batch end inside the workers' next batch: the state records how many
    of its rows were used, and a restored iterator passes over exactly those."""
    src = _SomeEmpty("train", num_frames=12, width=64, height=48)
    cfg = _cfg(num_workers=workers, shuffle=False)
    skip = TransformConfig(pose_grid=16, on_empty="skip", min_points=8)
    with pipeline.make_iterator(cfg, skip, source=src) as it:
        next(it)
        state = it.get_state()
        assert json.loads(state)["row"] > 0  # the first batch ended inside a worker batch
        expect = [next(it), next(it)]
        stats = dict(it.stats)
    with pipeline.make_iterator(cfg, skip, source=src) as fresh:
        fresh.set_state(state)
        assert _equal(next(fresh), expect[0]) and _equal(next(fresh), expect[1])
        assert fresh.stats == stats


def test_without_locations_keeps_what_a_source_is_not_where_it_lies():
    """The folders and files a source reads leave its descriptions (prepare's resume key, a saved
    position's source), in each form they take there; settings that merely contain such a word
    stay."""
    w = pipeline.without_locations
    assert w("Ho3dSource(split='train', len=4, root='/a/b', mano_dir=\"/m'\", valid_every=2)") == \
        "Ho3dSource(split='train', len=4, root=..., mano_dir=..., valid_every=2)"
    assert w({"source_kwargs": "{'root': '/data/x/', 'width': 320, 'cache_dir': '/c'}", "n": 3}) == \
        {"source_kwargs": "{'root': ..., 'width': 320, 'cache_dir': ...}", "n": 3}
    assert w(["--config.data.root=/data/HO3D_v3/", "data.models_dir=/m", "--config.data.batch_size=4",
              "--config.train.init_from=/runs/a", "data.roots=2"]) == \
        ["--config.data.root=...", "data.models_dir=...", "--config.data.batch_size=4",
         "--config.train.init_from=/runs/a", "data.roots=2"]
