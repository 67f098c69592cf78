"""The training machinery end to end, on the stand-in task (tests/training/standin.py).

One uninterrupted reference run (in this process, 1 CPU device) is shared by the tests that
compare against it: 4 fake devices give the same losses; a run SIGKILLed, then SIGTERMed, then
resumed ends bitwise equal; a workdir with a half-written and a damaged checkpoint resumes from
the last good one and also ends bitwise equal.
"""

import inspect
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from sgf_jax import config as config_lib
from sgf_jax.training import checkpointing, loop
from sgf_jax.training.metrics import read_metrics
from tests.training.standin import GRID, StandInTask, tiny_config

# the module's reference run: trained once, in one worker of `pytest -n`. Steps are listed with
# checkpointing.complete_steps, not a second Checkpointer: a writer's manager deletes unfinished
# saves in the background when it opens, and would race the next run's save of the same step.
pytestmark = pytest.mark.xdist_group("test_loop")

REPO = Path(__file__).resolve().parents[2]
SCRIPT = str(REPO / "tests" / "training" / "standin.py")
# 5 pose steps + 7 shape steps; checkpoints at 3, 5 (stage end), 6, 9, 12; a line per step.
RUN = {"train.pose_steps": 5, "train.shape_steps": 7, "train.log_every": 1,
       "train.checkpoint_every": 3, "train.keep_checkpoints": 3}
LOSS_RTOL = 1e-5  # 1 vs 4 devices: the same math, only the order of the batch reductions differs


def _run(workdir, **overrides):
    config = tiny_config(**{**RUN, **overrides})
    return loop.train_and_evaluate(config, workdir, task=StandInTask(config))


def _script(workdir, *flags, devices=1, env=None, **overrides):
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", **(env or {})}
    args = [f"--config.{k}={v}" for k, v in {**RUN, **overrides}.items()]
    return subprocess.Popen([sys.executable, SCRIPT, f"--workdir={workdir}", *args, *flags],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _losses(workdir):
    return {r["step"]: r["loss"] for r in read_metrics(workdir) if r["split"] == "train"}


def _params(workdir):
    _, variables = checkpointing.restore_for_inference(workdir)
    return jax.tree_util.tree_leaves_with_path(variables)


def _assert_bitwise_equal(a, b):
    assert [p for p, _ in a] == [p for p, _ in b]
    for (path, x), (_, y) in zip(a, b):
        assert np.array_equal(np.asarray(x), np.asarray(y)), f"differs at {path}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("reference")
    result = _run(workdir)
    assert result["status"] == "done" and result["step"] == 12
    return workdir


def test_reference_run_writes_metrics_checkpoints_and_validation(reference):
    steps = sorted(_losses(reference))
    assert steps == list(range(1, 13))
    assert checkpointing.complete_steps(reference / "checkpoints") == [6, 9, 12]  # keep the last 3
    val = [r for r in read_metrics(reference) if r["split"] == "val"][0]
    assert np.isfinite(val["err"]) and np.isfinite(val["baseline_err"]) and val["num_examples"] == 8
    config, variables, assets = checkpointing.restore_model(reference)
    assert config.train.pose_steps == 5 and set(variables["params"]) == {"posenet", "head"}
    np.testing.assert_array_equal(assets["voxel_centres"], StandInTask(config).model_assets["voxel_centres"])


class _CountingTask(StandInTask):
    """The stand-in, counting validation compiles (traces of evaluate) and baselines per stage."""

    def __init__(self, config):
        super().__init__(config)
        self.traces, self.baselines = [], []

    def evaluate(self, variables, batch, stage):
        self.traces.append(stage)
        return super().evaluate(variables, batch, stage)

    def baseline(self, val_batches, stage):
        self.baselines.append(stage)
        return super().baseline(val_batches, stage)


def test_validating_every_4_steps_leaves_the_training_bitwise_alone(reference, tmp_path):
    """train.eval_every=4: validation rows at steps 4 (pose), 8 and 12 (shape; 12 = the end), one
    compile and one baseline per stage, and the run ends bitwise equal to the reference (which
    validates only at the end): validation reads no training rng or data."""
    config = tiny_config(**{**RUN, "train.eval_every": 4})
    task = _CountingTask(config)
    result = loop.train_and_evaluate(config, tmp_path / "every4", task=task)
    assert result["status"] == "done" and result["step"] == 12
    val = [r for r in read_metrics(tmp_path / "every4") if r["split"] == "val"]
    assert [r["step"] for r in val] == [4, 8, 12]
    assert task.traces == ["pose", "shape"] and task.baselines == ["pose", "shape"]
    assert json.loads((tmp_path / "every4" / "val_metrics.json").read_text())["step"] == 12
    assert _losses(tmp_path / "every4") == _losses(reference)
    _assert_bitwise_equal(_params(tmp_path / "every4"), _params(reference))
    with pytest.raises(config_lib.ConfigError, match="train.eval_every must be >= 0"):
        config_lib.durations(tiny_config(**{"train.eval_every": -1}))


def test_a_second_run_in_a_workdir_in_use_stops_before_touching_it(reference, tmp_path, capsys):
    """While one run holds WORKDIR/.lock (here: this process, as a live run would), another
    refuses, naming the holder, and leaves the checkpoints, an unfinished save included, alone;
    once the holder is gone the same command resumes. The stand-in script is the second run."""
    workdir = tmp_path / "busy"
    shutil.copytree(reference, workdir)
    unfinished = workdir / "checkpoints" / f"13{checkpointing.TMP_MARKER}-1"
    unfinished.mkdir()  # the live run's save in progress: a second Checkpointer would delete it
    listing = lambda: sorted(p.name for p in (workdir / "checkpoints").iterdir())
    before = listing()
    with loop._workdir_lock(workdir, True):
        assert (workdir / ".lock").read_text().startswith(f"pid {os.getpid()} on ")
        proc = _script(workdir, **{"train.shape_steps": 8})
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 1, out
        assert "is in use by another training run (pid" in out and listing() == before, out
        with pytest.raises(loop.WorkdirInUseError, match="wait for it to end"):
            _run(workdir, **{"train.shape_steps": 8})
    assert listing() == before
    assert _run(workdir, **{"train.shape_steps": 8})["step"] == 13


def test_one_device_and_four_fake_devices_give_the_same_losses(reference, tmp_path):
    proc = _script(tmp_path / "four", devices=4, **{"train.stages": "pose", "train.pose_steps": 3})
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "devices: 4 x cpu" in out
    four, one = _losses(tmp_path / "four"), _losses(reference)
    np.testing.assert_allclose([four[s] for s in (1, 2, 3)], [one[s] for s in (1, 2, 3)],
                               rtol=LOSS_RTOL)
    # resumed on 1 device (the same process count): the 4-device checkpoint's state goes on
    assert _run(tmp_path / "four", **{"train.stages": "pose", "train.pose_steps": 5})["step"] == 5
    resumed = _losses(tmp_path / "four")
    np.testing.assert_allclose([resumed[s] for s in (4, 5)], [one[s] for s in (4, 5)], rtol=LOSS_RTOL)


def test_accumulated_steps_on_four_fake_devices_give_one_devices_losses(tmp_path):
    """train.accumulate=2 with a global batch of 8: micro-batches of 4, each split over the 4
    devices, give the 1-device run's losses; an accumulation the batch and the devices cannot
    split is refused before anything is written, naming both settings."""
    acc = {"train.stages": "pose", "train.pose_steps": 3, "data.batch_size": 8,
           "train.accumulate": 2, "eval.num_batches": 0}
    proc = _script(tmp_path / "four", devices=4, **acc)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "devices: 4 x cpu over 1 process(es); global batch 8 (8 per process) in 2 " \
           "micro-batches of 4" in out
    _run(tmp_path / "one", **acc)
    four, one = _losses(tmp_path / "four"), _losses(tmp_path / "one")
    np.testing.assert_allclose([four[s] for s in (1, 2, 3)], [one[s] for s in (1, 2, 3)],
                               rtol=LOSS_RTOL)
    with pytest.raises(config_lib.ConfigError, match=r"train.accumulate=3: data.batch_size=8 "
                                                     r"must be a multiple of train.accumulate"):
        _run(tmp_path / "refused", **{**acc, "train.accumulate": 3})
    with pytest.raises(config_lib.ConfigError, match=r"train.accumulate=0: expected the number of "
                                                     r"micro-batches per step, 1 or more"):
        _run(tmp_path / "refused", **{**acc, "train.accumulate": 0})
    assert not (tmp_path / "refused").exists()


def test_killed_then_preempted_run_resumes_bitwise(reference, tmp_path):
    workdir = tmp_path / "resumed"
    # SIGKILL while fetching the batch of step 9: the last checkpoint is step 6 (mid stage 2).
    proc = _script(workdir, "--signals=8:KILL")
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == -9, out
    assert checkpointing.complete_steps(workdir / "checkpoints")[-1] == 6
    # Resumed from 6; SIGTERM during the fetch for step 10 -> saves step 10 and exits cleanly.
    proc = _script(workdir, "--signals=9:TERM")
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "resumed from" in out and '"status": "preempted", "step": 10' in out
    result = _run(workdir)  # resumes from 10 and finishes
    assert result["status"] == "done" and result["step"] == 12
    _assert_bitwise_equal(_params(workdir), _params(reference))


def test_half_written_and_damaged_checkpoints_are_reported_and_skipped(reference, tmp_path, caplog):
    workdir = tmp_path / "damaged"
    shutil.copytree(reference, workdir)
    ckdir = workdir / "checkpoints"
    # A save killed mid-write (orbax's temporary directory, never renamed) ...
    partial = ckdir / "15.orbax-checkpoint-tmp-1234567"
    shutil.copytree(ckdir / "12", partial)
    (partial / "state" / "manifest.ocdbt").unlink(missing_ok=True)
    # ... and step 12 damaged afterwards (its array data gone): resume must fall back to 9.
    shutil.rmtree(ckdir / "12" / "state")
    (ckdir / "12" / "state").mkdir()
    metrics_before = len(read_metrics(workdir))
    with caplog.at_level("WARNING"):
        result = _run(workdir)
    assert "unfinished checkpoint" in caplog.text and "15.orbax-checkpoint-tmp" in caplog.text
    assert "step 12" in caplog.text and "cannot be restored" in caplog.text
    assert not partial.exists()  # cleaned up by the manager
    assert result["step"] == 12
    assert sorted(r["step"] for r in read_metrics(workdir)[metrics_before:]
                  if r["split"] == "train") == [10, 11, 12]
    _assert_bitwise_equal(_params(workdir), _params(reference))


def test_a_broken_config_json_reads_the_checkpoints_config(reference, tmp_path, caplog):
    """evaluate / export without --config: a config.json that no longer parses is reported by
    name and the config saved with the checkpoint is used (laid over the current defaults)."""
    from sgf_jax.evaluate import runner
    workdir = tmp_path / "broken"
    shutil.copytree(reference, workdir)
    assert runner.resolve_config(str(workdir), None, []).train.pose_steps == 5
    (workdir / "config.json").write_text('{"data": {"source": "syn')
    with caplog.at_level("WARNING"):
        config = runner.resolve_config(str(workdir), None, ["--config.eval.batch_size=2"])
    assert "config.json does not read" in caplog.text and str(workdir) in caplog.text
    assert config.train.pose_steps == 5 and config.eval.batch_size == 2


def test_a_config_that_does_not_build_leaves_the_runs_config_json(reference, tmp_path, capsys):
    """A typo on resume (an unknown stage, an unknown data source) stops before anything is
    written: the run's config.json is the one it trained with; the command says it in one line."""
    from sgf_jax import train
    workdir = tmp_path / "typo"
    shutil.copytree(reference, workdir)
    before = (workdir / "config.json").read_bytes()
    with pytest.raises(config_lib.ConfigError, match="unknown stage 'shapes'"):
        _run(workdir, **{"train.stages": "pose,shapes"})
    assert (workdir / "config.json").read_bytes() == before
    assert train.main([f"--workdir={workdir}", "--config.data.source=nope"]) == 2
    err = capsys.readouterr().err
    assert "error: data source 'nope': unknown; known: [" in err and "Traceback" not in err
    assert (workdir / "config.json").read_bytes() == before


def test_a_workdir_that_cannot_be_made_is_named_before_the_task_is_built(tmp_path, capsys,
                                                                         monkeypatch):
    """A file where the workdir or a folder above it would go (or, for a user other than root, a
    folder without write permission): one line naming the workdir, exit 2, before the data and
    models are built (they can take minutes on a real dataset) and with nothing written."""
    from sgf_jax import train
    from sgf_jax.training import task as task_lib

    def built(*_):
        raise AssertionError("the task was built before the workdir was checked")
    monkeypatch.setattr(task_lib, "build_task", built)
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    for workdir in (a_file, a_file / "run"):
        assert train.main([f"--workdir={workdir}", "--config.data.source=spheres"]) == 2
        err = capsys.readouterr().err
        assert f"error: workdir {workdir}: {a_file} is a file, not a folder" in err, err
        assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert train.main([f"--workdir={locked / 'run'}", "--config.data.source=spheres"]) == 2
        assert f"no permission to write in {locked}" in capsys.readouterr().err


@pytest.mark.parametrize("override, message", [
    ("optim.lr=-1", "OptimConfig: lr=-1.0 (must be > 0)"),
    ("optim.schedule=cos", "schedule='cos' (must be one of"),
    ("data.batch_size=0", "data.batch_size must be > 0, got 0"),
    ("data.batch_size=3", "data.batch_size=3 must be a positive multiple of the 2 device(s)"),
    ("eval.batch_size=0", "eval.batch_size=0 must be a positive multiple"),
    ("data.pose_grid=30", "PoseNetConfig.grid must be a positive multiple of 8, got 30 (the "
                          "models' settings: model.*, their grids data.pose_grid and data.shape_grid)"),
    ("data.shape_grid=12", "needs voxelnet.grid = shape.grid = 16, got 12"),
    ("model.dtype=float16", "compute dtype must be one of ['bfloat16', 'float32'], got 'float16'"),
    ("model.graformer.num_heads=3", "must be divisible by num_heads=3"),
    ("loss.obj_chamfer=-1", "loss.obj_chamfer=-1.0: loss weights must be >= 0"),
    ("data.cube_mm=0", "TransformConfig.cube_mm: expected > 0, got 0.0 (the data settings: data.*)"),
    ("data.on_empty=drop", "TransformConfig.on_empty: expected one of"),
    ("data.source=synth data.image_width=-5", "SynthConfig: image -5 x 120 pixels"),
    ("data.source=synth data.object_rotation=fix", "SynthConfig.object_rotation: 'fix'"),
    ("data.source=synth data.num_train=0", "data source 'synth', split 'train': no frames"),
    ("data.num_val=3", "split 'val': 3 frames, fewer than one validation batch (eval.batch_size=8"),
])
def test_the_command_refuses_a_bad_setting_before_training(tmp_path, capsys, monkeypatch, override,
                                                           message):
    """Each one, before any step or file: one line naming the setting, exit status 2 (the real
    task on the quick 'spheres' source: the models' settings are checked where their configs are
    built). The mesh claims 2 devices."""
    from sgf_jax import train
    from sgf_jax.training import sharding

    def past_the_checks(*_):
        raise AssertionError(f"--config.{override} was not refused")
    monkeypatch.setattr(sharding.Sharding, "num_devices", property(lambda self: 2))
    monkeypatch.setattr(loop, "write_text_atomic", past_the_checks)  # the run's first file
    argv = [f"--workdir={tmp_path / 'run'}", "--config.data.source=spheres",
            *(f"--config.{o}" for o in override.split())]
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert "error: " in err and message in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


def test_a_corrupt_dataset_file_is_named_and_no_setting_blamed(tmp_path, capsys, monkeypatch):
    """A dataset file that does not parse (HO-3D's train.txt, a DexYCB calibration YAML) or a
    pickle the allow-list refuses stops the command before any file is written, in one line naming
    the file, and does not send the user to the data settings as a bad setting would."""
    import os
    import pickle

    from sgf_jax import train
    from sgf_jax.data import fixtures

    def past_the_checks(*_):
        raise AssertionError("the corrupt file was not refused")
    monkeypatch.setattr(loop, "write_text_atomic", past_the_checks)
    ho3d, dexycb = tmp_path / "ho3d", tmp_path / "dexycb"
    ho3d.mkdir()
    (ho3d / "train.txt").write_text("ABF10/0000\nABF10 0001\n")
    calib = dexycb / "calibration" / "intrinsics"
    calib.mkdir(parents=True)
    (calib / "836212060125_640x480.yml").write_text("color: [fx: 1\n")
    tampered = tmp_path / "tampered"
    (tampered / "train" / "ABF10" / "meta").mkdir(parents=True)
    (tampered / "train.txt").write_text("ABF10/0000\n")
    (tmp_path / "YCB_Video_Models" / "models").mkdir(parents=True)  # beside the root: HO-3D's
    meta = tampered / "train" / "ABF10" / "meta" / "0000.pkl"
    meta.write_bytes(pickle.dumps({"objName": os.getcwd}))  # names a function: refused
    monkeypatch.setenv("SGF_JAX_MANO_DIR", str(tmp_path / "mano"))
    fixtures.write_fake_mano(str(tmp_path / "mano"))
    for config, root, message in [
            ("configs/ho3d_v3.py", tampered, f"{meta}: "),
            ("configs/ho3d_v3.py", ho3d, f"{ho3d / 'train.txt'}:2: expected 'SEQ/NNNN', got 'ABF10 0001'"),
            ("configs/dexycb_s1.py", dexycb, f"{calib / '836212060125_640x480.yml'}: not valid YAML")]:
        argv = [f"--config={config}", f"--workdir={tmp_path / 'run'}", f"--config.data.root={root}"]
        assert train.main(argv) == 2
        err = capsys.readouterr().err
        assert f"error: {message}" in err and "Traceback" not in err, err
        assert "data settings" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


class _OtherHead(StandInTask):
    """The stand-in with a head layer of another width (as another model setting would give)."""

    def init(self, rng, batch):
        variables = super().init(rng, batch)
        variables["params"]["head"]["Dense_0"]["bias"] = jax.numpy.zeros(9)
        return variables


def test_resuming_with_another_model_says_so_and_moves_nothing(reference, tmp_path):
    """Another model, or another optimizer state: not damage, so no older step is tried, no
    checkpoint renamed, config.json kept."""
    workdir = tmp_path / "other"
    shutil.copytree(reference, workdir)
    listing = lambda: sorted(p.name for p in (workdir / "checkpoints").iterdir())
    before, config_json = listing(), (workdir / "config.json").read_bytes()
    config = tiny_config(**{**RUN, "train.shape_steps": 9})
    with pytest.raises(checkpointing.IncompatibleCheckpointError,
                       match=r"checkpoint step 12 in .* was written by another model than this "
                             r"config builds: params/head/Dense_0/bias: stored \(8,\), this config "
                             r"\(9,\)\. Resume with the settings"):
        loop.train_and_evaluate(config, workdir, task=_OtherHead(config))
    with pytest.raises(checkpointing.IncompatibleCheckpointError,
                       match=r"written by another optimizer .*opt_state/1/.*: only in this "
                             r"config.*--config.train.init_from="):
        _run(workdir, **{"train.shape_steps": 9, "optim.clip_norm": 1.0})  # adds a chain stage
    assert listing() == before and (workdir / "config.json").read_bytes() == config_json
    assert _run(workdir, **{"train.shape_steps": 9})["step"] == 14  # the right model resumes


def test_stage_two_from_another_runs_checkpoint_keeps_posenet_frozen(reference, tmp_path, caplog):
    with caplog.at_level("WARNING", logger="sgf_jax"):
        result = _run(tmp_path, **{"train.stages": "shape", "train.shape_steps": 2,
                                   "train.init_from": str(reference)})
    assert result["step"] == 2 and "frozen at initialisation" not in caplog.text
    _, ref = checkpointing.restore_for_inference(reference)
    _, new = checkpointing.restore_for_inference(tmp_path)
    for coll in ("params", "batch_stats"):  # PoseNet: taken over, then frozen (BN in eval mode)
        _assert_bitwise_equal(jax.tree_util.tree_leaves_with_path(new[coll]["posenet"]),
                              jax.tree_util.tree_leaves_with_path(ref[coll]["posenet"]))
    assert not np.array_equal(new["params"]["head"]["Dense_1"]["kernel"],
                              ref["params"]["head"]["Dense_1"]["kernel"])


def test_stage_two_alone_without_init_from_warns_that_posenet_stays_random(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="sgf_jax"):
        assert _run(tmp_path, **{"train.stages": "shape", "train.shape_steps": 1})["step"] == 1
    assert ("posenet: trained by no stage of train.stages=shape and not loaded by "
            "train.init_from, so frozen at initialisation") in caplog.text


def test_nan_in_a_batch_stops_cleanly_keeping_the_last_good_checkpoint(tmp_path):
    import grain
    # the example at position 4 * 7 (first of the batch of step 8) carries a NaN voxel
    nan_index = int(grain.MapDataset.range(0, 10_000).shuffle(seed=0)[4 * 7])
    config = tiny_config(**RUN)
    with pytest.raises(loop.NonFiniteLossError) as err:
        loop.train_and_evaluate(config, tmp_path, task=StandInTask(config, nan_index=nan_index))
    msg = str(err.value)
    assert "at step 8" in msg and "last good checkpoint: step 6" in msg
    assert checkpointing.complete_steps(tmp_path / "checkpoints") == [3, 5, 6]
    assert read_metrics(tmp_path)[-1]["nonfinite"] == 1


def test_thirty_steps_reduce_the_loss(tmp_path):
    result = _run(tmp_path, **{"train.stages": "pose", "train.pose_steps": 30,
                               "train.checkpoint_every": 30, "optim.lr": 3e-2})
    losses = _losses(tmp_path)
    assert result["step"] == 30
    assert np.mean([losses[s] for s in range(26, 31)]) < 0.5 * np.mean([losses[s] for s in range(1, 6)])


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_on_loopback_train_two_steps(tmp_path):
    port = _free_port()
    common = [f"--coordinator=127.0.0.1:{port}", "--num_processes=2", "--cpu_collectives=gloo"]
    procs = [_script(tmp_path, *common, f"--process_id={i}",
                     **{"train.stages": "pose", "train.pose_steps": 2, "train.checkpoint_every": 2,
                        "eval.num_batches": 1, "train.eval_every": 1, "train.accumulate": 2})
             for i in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    # (the other multi-process tests run unaccumulated steps)
    assert "devices: 2 x cpu over 2 process(es); global batch 4 (2 per process) in 2 " \
           "micro-batches of 2" in outs[0]
    assert checkpointing.complete_steps(tmp_path / "checkpoints") == [2]
    assert sorted(_losses(tmp_path)) == [1, 2]
    # validated after step 1 (train.eval_every) and at the end, both processes together
    assert [r["step"] for r in read_metrics(tmp_path) if r["split"] == "val"] == [1, 2]
    assert sorted(p.name for p in (tmp_path / "checkpoints" / "2" / "data").iterdir()
                  if p.suffix == ".json") == ["process_0-of-2.json", "process_1-of-2.json"]
    # ... and one process (this one, 1 device) reads it back for export / evaluation
    _, variables, assets = checkpointing.restore_model(tmp_path)
    assert set(variables["params"]) == {"posenet", "head"} and assets["voxel_centres"].shape == (GRID,)


@pytest.mark.skipif("shutdown_timeout_seconds" not in inspect.signature(jax.distributed.initialize).parameters,
                    reason="this jax (0.6) has no shutdown_timeout_seconds: its 300 s stay")
def test_an_error_in_one_process_ends_the_others_soon(tmp_path):
    """Process 0 alone cannot write (a real EFBIG under RLIMIT_FSIZE: config.json, which only it
    writes) while process 1 waits for it in a collective: process 0 names the file, waits
    --shutdown_timeout seconds at exit, and then jax's runtime stops both (with jax's default of
    300 s the job hung for 5 minutes)."""
    port = _free_port()
    common = [f"--coordinator=127.0.0.1:{port}", "--num_processes=2", "--cpu_collectives=gloo",
              "--shutdown_timeout=5"]
    t0 = time.monotonic()
    procs = [_script(tmp_path, *common, f"--process_id={i}", *(["--file_size_limit=512"] if i == 0 else []),
                     **{"train.stages": "pose", "train.pose_steps": 2, "eval.num_batches": 0})
             for i in range(2)]
    outs = [p.communicate(timeout=150)[0] for p in procs]
    assert time.monotonic() - t0 < 120, outs  # startup, the 5 s, the teardown
    assert f"File too large: '{tmp_path / 'config.json'}'" in outs[0], outs[0][-3000:]
    assert procs[0].returncode != 0 and procs[1].returncode != 0
    assert "RESULT" not in outs[1] and not (tmp_path / "config.json").exists()


@pytest.mark.parametrize("flags, message", [
    (["--coordinator", "127.0.0.1:12355", "--num_processes", "2", "--process_id", "5"],
     "--process_id 5: expected 0..1 (--num_processes 2)"),
    (["--coordinator", "node0", "--num_processes", "2", "--process_id", "0"],
     "--coordinator 'node0': expected HOST:PORT"),
    (["--coordinator", "127.0.0.1:12355"], "--coordinator needs --num_processes > 0 and --process_id >= 0"),
    (["--shutdown_timeout", "-5"], "--shutdown_timeout must be >= 0 seconds, got -5"),
    (["--cpu_collectives", "glo"], "--cpu_collectives 'glo': "),
])
def test_multi_host_flags_out_of_range_are_named_before_anything_starts(tmp_path, capsys, flags, message):
    """Each was jax's traceback (an IndexError for a coordinator without a port); now one line,
    exit 2, before jax.distributed starts or the workdir is made."""
    from sgf_jax import train
    assert train.main([f"--workdir={tmp_path / 'run'}", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and "Traceback" not in err, err
    assert not (tmp_path / "run").exists() and jax.process_count() == 1


def test_a_slurm_job_needs_no_address_flags(tmp_path):
    """Two tasks of a (stand-in) SLURM job: jax.distributed finds the coordinator, process count
    and ids in SLURM_* (what launch/*.sbatch rely on); only the CPU collectives are a flag."""
    base = 65536 - 2 ** 12  # jax's SLURM coordinator port: base + SLURM_JOB_ID % 4096
    for _ in range(50):
        job = int(np.random.default_rng().integers(0, 2 ** 12))
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", base + job))
                break
            except OSError:
                continue
    slurm = {"SLURM_JOB_ID": str(job), "SLURM_STEP_NODELIST": "127.0.0.1", "SLURM_NTASKS": "2",
             "SLURM_STEP_NUM_NODES": "1"}
    procs = [_script(tmp_path, "--cpu_collectives=gloo",
                     env={**slurm, "SLURM_PROCID": str(i), "SLURM_LOCALID": str(i)},
                     **{"train.stages": "pose", "train.pose_steps": 1, "train.checkpoint_every": 1,
                        "eval.num_batches": 0}) for i in range(2)]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "devices: 2 x cpu over 2 process(es); global batch 4 (2 per process)" in outs[0]
    assert checkpointing.complete_steps(tmp_path / "checkpoints") == [1]


def test_resuming_on_another_process_count_stops_or_restarts_the_data_stream(tmp_path, caplog):
    """The newest checkpoint saved by 2 processes (a data position per process), an older one by
    1: a 1-process resume stops in one line naming both counts and the way on, moving and
    renaming nothing (it used to take the newest for damaged, rename it '.damaged' and resume
    from the older one); with train.on_data_mismatch=restart it restores the newest's model and
    optimizer and trains on from there, on a new data stream (number 4, the step: other batches
    than the run's first ones, which it used to see again), which its checkpoints record: a later
    resume takes up that stream's position, as if the run had not stopped."""
    run = tmp_path / "run"
    _run(run, **{"train.stages": "pose", "train.pose_steps": 4, "train.checkpoint_every": 2,
                 "eval.num_batches": 0})
    data = run / "checkpoints" / "4" / "data"
    shutil.move(data / "process_0-of-1.json", data / "process_0-of-2.json")  # as 2 processes save
    shutil.copy(data / "process_0-of-2.json", data / "process_1-of-2.json")
    more = {"train.stages": "pose", "train.pose_steps": 5, "train.checkpoint_every": 5,
            "eval.num_batches": 0}
    with pytest.raises(checkpointing.IncompatibleCheckpointError,
                       match=r"step 4 .*\(processes: saved by 2, this run has 1\).*"
                             r"--config\.train\.on_data_mismatch=restart"):
        _run(run, **more)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["2", "4"]
    straight = tmp_path / "straight"
    shutil.copytree(run, straight)
    losses = _losses(run)
    restart = {"train.on_data_mismatch": "restart"}
    with caplog.at_level("WARNING", logger="sgf_jax"):
        result = _run(run, **more, **restart)
    assert "a new data stream starts (number 4" in caplog.text
    assert result["step"] == 5 and checkpointing.complete_steps(run / "checkpoints") == [2, 4, 5]
    assert sorted(_losses(run)) == [1, 2, 3, 4, 5] and _losses(run)[4] == losses[4]
    meta = {s: json.loads((run / "checkpoints" / str(s) / "meta" / "metadata").read_text())
            for s in (4, 5)}  # read as files: a second Checkpointer would race the next run's saves
    assert meta[5]["data_stream"] == 4 and meta[4]["data_stream"] == 0
    config = tiny_config(**RUN)
    first = [next(StandInTask(config).train_iterator(2, 0, 1, stream=n))["vox"] for n in (0, 4)]
    assert not np.array_equal(*first)  # stream 4 does not begin with the run's first batch

    # stopped at 5 and resumed to 7 (no restart flag: stream 4's position is taken up) equals
    # restarting at 4 and going straight to 7
    resumed = _run(run, **{**more, "train.pose_steps": 7})
    assert resumed["step"] == 7
    _run(straight, **{**more, "train.pose_steps": 7, **restart})
    assert _losses(run) == _losses(straight)
    _assert_bitwise_equal(_params(run), _params(straight))
    with pytest.raises(config_lib.ConfigError, match="train.on_data_mismatch='again'"):
        _run(run, **{"train.on_data_mismatch": "again"})


def test_a_task_whose_iterator_takes_no_stream_is_told_what_a_restart_needs():
    class OlderTask(StandInTask):  # the task protocol before train_iterator's stream=
        def train_iterator(self, batch, shard, count):
            return super().train_iterator(batch, shard, count)

    stream = loop._TrainStream(OlderTask(tiny_config()), 2)
    assert stream.open(0) is stream.it  # its own stream needs nothing
    with pytest.raises(TypeError, match=r"OlderTask.train_iterator takes no stream= argument: .*"
                                        r"train.on_data_mismatch=restart.*\(stream 4"):
        stream.open(4)
    stream.close()


def test_a_checkpoint_that_cannot_be_written_stops_the_run_keeping_the_last_good_one(tmp_path):
    """A save that fails (here a real EFBIG: a file-size limit below the checkpoint's files, as
    a full disk or quota fails) stops the run with one message naming the step, the OS's reason
    and the step to resume from; the same command with room resumes from it."""
    _run(tmp_path, **{"train.stages": "pose", "train.pose_steps": 2, "train.checkpoint_every": 2,
                      "eval.num_batches": 0})
    more = {"train.stages": "pose", "train.pose_steps": 4, "train.checkpoint_every": 1,
            "eval.num_batches": 0}
    proc = _script(tmp_path, "--file_size_limit=4096", **more)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 4, out
    line = next(x for x in out.splitlines() if x.startswith("CHECKPOINT_WRITE:"))
    assert (f"checkpoint step 3 could not be written in {tmp_path / 'checkpoints'}: File too large. "
            "Training stopped; free space there (or lower train.keep_checkpoints), then the same "
            "command resumes from step 2 (the newest complete one)") in line, line
    # without orbax's background tracebacks nor tensorstore's closed-loop callbacks (some 800
    # lines before runtime.quiet_failed_write_noise)
    assert "Traceback" not in out and "Event loop is closed" not in out, out[-3000:]
    assert checkpointing.complete_steps(tmp_path / "checkpoints") == [2]
    assert _run(tmp_path, **more)["step"] == 4 and sorted(_losses(tmp_path)) == [1, 2, 3, 4]


def test_a_full_disk_while_writing_the_metrics_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    """metrics.jsonl's write on a full disk (a real EFBIG under a file-size limit, in a child
    process) names the file; the train command prints such an error in one line, exit status 1."""
    import errno

    from sgf_jax import train
    code = ("import resource, signal, sys\n"
            "from sgf_jax.training.metrics import MetricsWriter\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "w = MetricsWriter(sys.argv[1])\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (512, 512))\n"
            "try:\n"
            "    for step in range(100):\n"
            "        w.write(step, {'loss': 0.5})\n"
            "except OSError as err:\n"
            "    print('ERRNO', err.errno, err.filename)\n")
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert f"ERRNO {errno.EFBIG} {tmp_path / 'metrics.jsonl'}" in res.stdout, res.stdout + res.stderr

    def full(config, workdir):
        raise OSError(errno.ENOSPC, "No space left on device", str(Path(workdir) / "metrics.jsonl"))
    monkeypatch.setattr(loop, "train_and_evaluate", full)
    assert train.main([f"--workdir={tmp_path}"]) == 1
    err = capsys.readouterr().err
    assert (f"error: writing in {tmp_path} ({tmp_path / 'metrics.jsonl'}): No space left on device. "
            "Free space there, then the same command starts afresh (no checkpoint yet)\n") == err
    (tmp_path / "checkpoints" / "7").mkdir(parents=True)
    assert train.main([f"--workdir={tmp_path}"]) == 1
    assert capsys.readouterr().err.endswith("then the same command resumes from step 7\n")
