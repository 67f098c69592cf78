"""Exported artifact: equal to the in-process function, any batch size, standalone loader, refusals."""
import json
import os
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

from sgf_jax.inference import artifact, exporter

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "inference"))
import tiny_model  # noqa: E402

# conftest.spheres_run (a ~50 s training run) and this module's exported artifact: built once,
# in one worker of `pytest -n`
pytestmark = pytest.mark.xdist_group("spheres_run")

G = 8


def _inputs(b, seed=0):
    rng = np.random.default_rng(seed)
    return {"vd_pose": (rng.random((b, G, G, G)) < 0.2).astype(np.uint8),
            "vd_shape": (rng.random((b, G // 2, G // 2, G // 2)) < 0.3).astype(np.uint8),
            "center": rng.normal(size=(b, 3)).astype(np.float32) * 50 + [0, 0, 500],
            "cube": np.full((b,), 200.0, np.float32)}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("artifact"))
    infer, variables, hf, of = tiny_model.make(G)
    spec = exporter.ArtifactSpec(pose_grid=G, shape_grid=G // 2, cube_mm=200.0, hand_faces=hf, obj_faces=of,
                                 config={"model": {"grid": G}, "name": "tiny"})
    manifest = exporter.export_artifact(out, infer, variables, spec)
    return out, infer, variables, manifest


def test_manifest_contents(exported):
    out, _, _, m = exported
    assert m["platforms"] == ["cpu", "cuda"]
    assert m["inputs"]["vd_pose"] == {"shape": ["b", G, G, G], "dtype": "uint8"}
    assert m["outputs"]["hand_verts"] == {"shape": ["b", 6, 3], "dtype": "float32"}
    assert m["output_units"]["hand_verts"].startswith("mm")
    assert len(m["hand_faces"]) == 3 and m["versions"]["jax"] == jax.__version__
    assert sorted(os.listdir(out)) == ["function.jax", "manifest.json", "params.npz", "sgf_artifact.py"]


def test_exported_equals_in_process_for_unseen_batch_sizes(exported):
    out, infer, variables, _ = exported
    art = artifact.load(out)
    reference = jax.jit(exporter.camera_function(infer))
    flat = exporter.flatten_variables(variables)
    for b in (1, 3):  # export used a symbolic batch: neither size was traced at export time
        x = _inputs(b, seed=b)
        got = art(x["vd_pose"], x["vd_shape"], x["center"], x["cube"])
        want = reference(flat, x)
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_allclose(got[k], np.asarray(want[k]), rtol=1e-6, atol=1e-4)
        assert got["hand_verts"].shape == (b, 6, 3)
    # outputs are in mm around the given center: cube-frame tanh outputs lie within +-100 mm
    assert np.all(np.abs(got["hand_verts"] - x["center"][:, None]) <= 100.0 + 1e-3)
    with pytest.raises(artifact.ArtifactError, match="vd_pose"):
        art(x["vd_pose"][:, :4], x["vd_shape"], x["center"])


# the first lines of a script run where sgf_jax cannot be imported
_WITHOUT_SGF_JAX = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == 'sgf_jax' or name.startswith('sgf_jax.'):
            raise ImportError('sgf_jax blocked for this test')
sys.meta_path.insert(0, Block())
"""


def test_loader_needs_no_sgf_jax(exported, tmp_path):
    out = exported[0]
    script = _WITHOUT_SGF_JAX + f"""
sys.path.insert(0, {out!r})
import numpy as np, sgf_artifact
a = sgf_artifact.load({out!r})
r = a(np.zeros((2, {G}, {G}, {G}), np.uint8), np.zeros((2, {G // 2}, {G // 2}, {G // 2}), np.uint8), np.zeros((2, 3)))
assert not [m for m in sys.modules if m.startswith('sgf_jax')]
print('OK', r['hand_verts'].shape)
"""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=str(tmp_path), env=env)
    assert res.returncode == 0, res.stderr
    assert "OK (2, 6, 3)" in res.stdout


_LOAD_STANDALONE = """
import warnings
sys.path.insert(0, {out!r})
import numpy as np, sgf_artifact
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    a = sgf_artifact.load({out!r})
p = sgf_artifact.load({out!r}, cpu_kernels=False)
with warnings.catch_warnings():
    warnings.simplefilter('ignore')
    again = sgf_artifact.load({out!r}).cpu_kernels  # loaded again: its kernels are registered once
assert again.split(':')[0] == a.cpu_kernels.split(':')[0], again
rng = np.random.default_rng(5)
x = ((rng.random((3, {G}, {G}, {G})) < 0.3).astype(np.uint8), (rng.random((3, {g}, {g}, {g})) < 0.3).astype(np.uint8),
     rng.normal(size=(3, 3)).astype(np.float32) * 50 + [0, 0, 500])
ra, rp = a(*x), p(*x)
assert sorted(ra) == sorted(rp)
print('STATUS', a.cpu_kernels.replace(chr(10), ' / '), '|', p.cpu_kernels.split(' ')[0])
print('DIFF', max(float(np.abs(ra[k] - rp[k]).max()) for k in ra), max(float(np.abs(rp[k]).max()) for k in rp))
print('WARN', ' '.join(str(w.message) for w in caught).replace(chr(10), ' / '))
assert not [m for m in sys.modules if m.startswith('sgf_jax')]
"""


def test_cpu_kernel_program_is_built_and_run_by_the_standalone_loader(tmp_path):
    """Exported on CPU with the C++ kernels, the artifact also carries the program that calls them,
    their source and builder: a process without sgf_jax builds them (into $SGF_ARTIFACT_CACHE) and
    runs that program, equal to the portable one; with a compiler that fails it warns, says why,
    and runs the portable program; SGF_ARTIFACT_CPU_KERNELS=0 asks for the portable one."""
    from sgf_jax.models import cpu_kernels, ffi_build
    if ffi_build.compiler() is None or cpu_kernels.load() is None:
        pytest.skip("no C++ compiler: the artifact carries no CPU-kernel program here")
    out = str(tmp_path / "art")
    infer, variables, hf, of = tiny_model.make(G, sgf_conv=True)
    m = exporter.export_artifact(out, infer, variables, exporter.ArtifactSpec(G, G // 2, 200.0, hf, of))
    assert m["cpu_kernels"] == {"vector_width": cpu_kernels.load().vector_width,
                                "targets": {cpu_kernels.CONV_TARGET: "SgfConv3d"},
                                "build_parts": cpu_kernels.BUILD_PARTS}
    assert {"cpu_function", "cpu_kernels_source", "cpu_kernels_builder"} <= set(m["files"])
    script = _WITHOUT_SGF_JAX + _LOAD_STANDALONE.format(out=out, G=G, g=G // 2)

    def run(**env):
        res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=str(tmp_path),
                             env=dict(os.environ, JAX_PLATFORMS="cpu", **env))
        assert res.returncode == 0, res.stderr
        return dict(line.split(" ", 1) for line in res.stdout.splitlines() if line[:4] in ("STAT", "DIFF", "WARN"))

    cache = tmp_path / "cache"
    got = run(SGF_ARTIFACT_CACHE=str(cache))
    assert got["STATUS"] == "on | off" and got["WARN"] == ""
    diff, scale = map(float, got["DIFF"].split())
    assert diff <= 1e-5 * max(scale, 1.0), got  # mm; the kernels and XLA differ in summation order only
    assert len(list(cache.glob("cpu_kernels-*.so"))) == 1

    bad = tmp_path / "cxx"
    bad.write_text("#!/bin/sh\necho 'fake 1.0'\n[ \"$1\" = --version ] && exit 0\n"
                   "echo 'boom: no such header' >&2\nexit 1\n")
    bad.chmod(0o755)
    got = run(SGF_ARTIFACT_CACHE=str(cache), CXX=str(bad))
    assert got["STATUS"].startswith("unavailable: compiling") and "boom: no such header" in got["STATUS"]
    assert "portable program" in got["WARN"] and float(got["DIFF"].split()[0]) == 0.0
    assert run(SGF_ARTIFACT_CPU_KERNELS="0")["STATUS"].startswith("off")


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def _edit_manifest(d, fn):
    path = os.path.join(d, "manifest.json")
    with open(path) as f:
        m = json.load(f)
    fn(m)
    with open(path, "w") as f:
        json.dump(m, f)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format_version=2), "format version 2"),
    (lambda m: m.pop("outputs"), "missing fields \\['outputs'\\]"),
    (lambda m: m.update(pose_grid=16), "pose_grid 16"),
    (lambda m: m["outputs"].pop("obj_verts"), "outputs"),
    (lambda m: m.update(format="something-else"), "expected 'sgf_jax-inference'"),
])
def test_mismatched_manifest_is_refused(exported, tmp_path, edit, message):
    d = _copy(exported[0], str(tmp_path / "a"))
    _edit_manifest(d, edit)
    with pytest.raises(artifact.ArtifactError, match=message):
        artifact.load(d)


def test_foreign_params_file_is_refused(exported, tmp_path):
    d = _copy(exported[0], str(tmp_path / "a"))
    np.savez(os.path.join(d, "params.npz"), x=np.zeros(3))
    with pytest.raises(artifact.ArtifactError, match="sha256"):
        artifact.load(d)
    with pytest.raises(artifact.ArtifactError, match="do not match manifest 'params'"):
        artifact.load(d, check_hashes=False)
    with pytest.raises(artifact.ArtifactError, match="no manifest.json"):
        artifact.load(str(tmp_path))


def test_export_over_an_artifact_never_leaves_a_mix(tmp_path, monkeypatch):
    """Re-exporting into an artifact's folder replaces it; an export stopped before its manifest is
    in place leaves no manifest (the loader's error says to export again), not new files under the
    old manifest; files in the folder that no export wrote are kept, and a file the old manifest
    listed that the new export does not write is removed."""
    out = str(tmp_path / "art")
    first = tiny_model.make(G, seed=0)
    second = tiny_model.make(G, seed=1)
    spec = exporter.ArtifactSpec(G, G // 2, 200.0, first[2], first[3])
    exporter.export_artifact(out, first[0], first[1], spec, cpu_kernels=False)
    (tmp_path / "art" / "notes.txt").write_text("mine")
    (tmp_path / "art" / "function_cpu_kernels.jax").write_bytes(b"old")  # as if the old export had one
    _edit_manifest(out, lambda m: m["files"].update(cpu_function={"path": "function_cpu_kernels.jax", "sha256": "0"}))

    real_replace = os.replace

    def killed_before_manifest(src, dst):
        if os.path.basename(dst) == "manifest.json":
            raise KeyboardInterrupt  # the process stops here
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed_before_manifest)
    with pytest.raises(KeyboardInterrupt):
        exporter.export_artifact(out, second[0], second[1], spec, cpu_kernels=False)
    monkeypatch.setattr(os, "replace", real_replace)
    with pytest.raises(artifact.ArtifactError, match="no manifest.json.*export again"):
        artifact.load(out)
    os.makedirs(os.path.join(out, exporter.STAGE_PREFIX + "killed"))  # what a SIGKILL leaves

    exporter.export_artifact(out, second[0], second[1], spec, cpu_kernels=False)
    assert sorted(os.listdir(out)) == ["function.jax", "manifest.json", "notes.txt", "params.npz", "sgf_artifact.py"]
    x = _inputs(2)
    got = artifact.load(out)(x["vd_pose"], x["vd_shape"], x["center"], x["cube"])
    want = jax.jit(exporter.camera_function(second[0]))(exporter.flatten_variables(second[1]), x)
    for k in want:
        np.testing.assert_allclose(got[k], np.asarray(want[k]), rtol=1e-6, atol=1e-4)


def test_hand_object_net_exports_with_a_symbolic_batch(tmp_path):
    """The real HandObjectNet (tiny: grid 8/4, icosphere-1 meshes, random parameters from its
    abstract shapes) lowers for cpu and cuda with a symbolic batch; compiling it is left to the
    tiny stand-in tests above (a full compile of the network takes ~30 s on a loaded 2-core CPU)."""
    import jax.numpy as jnp
    from sgf_jax.geometry.icosphere import icosphere
    from sgf_jax.models.graformer import GraFormerConfig
    from sgf_jax.models.pipeline import HandObjectNet, HandObjectNetConfig, init, make_infer
    from sgf_jax.models.posenet import PoseNetConfig
    from sgf_jax.models.shape_graformer import ShapeGraFormerConfig
    from sgf_jax.models.voxelnet import VoxelNetConfig

    hv, hf = icosphere(1)
    ov, of = icosphere(1)
    cfg = HandObjectNetConfig(
        PoseNetConfig(grid=8, width=0.25), VoxelNetConfig(grid=4, width=0.25),
        ShapeGraFormerConfig(grid=4, graformer=GraFormerConfig(hidden=16, num_layers=1, num_heads=2),
                             fv_features=8, shape_features=8, shape_width=2))
    reg = np.zeros((21, len(hv)), np.float32)
    reg[np.arange(21), np.arange(21)] = 1.0
    model = HandObjectNet(cfg, hv * 80.0, hf, ov, of, reg)
    batch = {"vd_pose": jnp.zeros((1, 8, 8, 8, 1)), "vd_shape": jnp.zeros((1, 4, 4, 4, 1))}
    shapes = jax.eval_shape(lambda r: init(model, r, batch), jax.random.key(0))
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: (rng.normal(size=s.shape) * 0.05).astype(s.dtype), shapes)
    m = exporter.export_artifact(str(tmp_path), make_infer(model), variables,
                                 exporter.ArtifactSpec(8, 4, 200.0, hf, of))
    assert m["outputs"]["hand_verts"]["shape"] == ["b", 42, 3]
    assert m["outputs"]["hand_joints_posenet"]["shape"] == ["b", 21, 3]
    assert m["outputs"]["obj_corners"]["shape"] == ["b", 8, 3]
    assert m["platforms"] == ["cpu", "cuda"]
    from sgf_jax.models import cpu_kernels
    if cpu_kernels.load() is not None:  # and the CPU program with the C++ kernels, symbolic batch too
        assert {cpu_kernels.CONV_TARGET, cpu_kernels.CHEB_LAYER_TARGET} <= set(m["cpu_kernels"]["targets"])
    art = artifact.load(str(tmp_path))  # deserialises and checks, no compile
    assert art.exported.in_avals[-2].shape[1:] == (8, 8, 8)  # inputs flatten by name: ..., vd_pose, vd_shape


def test_export_from_a_trained_workdir_needs_no_dataset(spheres_run, tmp_path, monkeypatch, caplog):
    """A short real run (spheres source, both stages; conftest.spheres_run) saves the model's
    meshes with its checkpoints; `python -m sgf_jax.export` rebuilds the model from the checkpoint
    alone, so with the data source unavailable it still writes an artifact, equal to the
    in-process model built from the source. A checkpoint without assets (older sgf_jax) falls
    back to the source."""
    import shutil

    import jax.numpy as jnp
    from sgf_jax import export
    from sgf_jax.data import sources
    from sgf_jax.models import conv3d
    from sgf_jax.models.pipeline import make_infer
    from sgf_jax.training import checkpointing, task as task_lib

    config, run_dir, result = spheres_run
    assert result["status"] == "done"
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)  # assets are removed from its checkpoints below
    task = task_lib.build_task(config)  # opens the source: the reference model and meshes
    _, variables, assets = checkpointing.restore_model(work)
    assert sorted(assets) == sorted(task.model_assets)
    for k, v in task.model_assets.items():
        np.testing.assert_array_equal(assets[k], v, err_msg=k)

    def unavailable(*args, **kwargs):
        raise FileNotFoundError("the dataset is not on this machine")

    with monkeypatch.context() as m:
        m.setattr(sources, "make_source", unavailable)
        with pytest.raises(FileNotFoundError):
            task_lib.build_task(config)
        assert export.main(["--workdir", str(work), "--out", str(tmp_path / "art"),
                            "--platforms", "cpu"]) == 0
    art = artifact.load(str(tmp_path / "art"), cpu_kernels=False)  # the portable program, compared below
    rng = np.random.default_rng(3)
    vd_pose = (rng.random((2, 16, 16, 16)) < 0.2).astype(np.uint8)
    vd_shape = (rng.random((2, 8, 8, 8)) < 0.2).astype(np.uint8)
    center = np.array([[10.0, -5.0, 500.0], [0.0, 0.0, 650.0]], np.float32)
    cube = np.array([200.0, 250.0], np.float32)
    got = art(vd_pose, vd_shape, center, cube)
    # the artifact's program is the portable one (pure XLA: stacked convolutions, gathered graph
    # propagation); compare with that, not with the in-process C++ kernels: after one training step
    # the heatmaps are nearly flat and their argmax flips on round-off (kernels vs XLA agree to
    # float precision: tests/models/test_conv3d.py, test_graph_ops.py)
    with conv3d.portable():
        want = jax.jit(exporter.camera_function(make_infer(task.model)))(
            exporter.flatten_variables(variables),
            {"vd_pose": jnp.asarray(vd_pose), "vd_shape": jnp.asarray(vd_shape),
             "center": jnp.asarray(center), "cube": jnp.asarray(cube)})
    assert sorted(got) == sorted(want)
    for k in got:
        np.testing.assert_allclose(got[k], np.asarray(want[k]), atol=1e-3, err_msg=k)  # mm

    for step_dir in (work / "checkpoints").iterdir():  # as written before assets were saved
        shutil.rmtree(step_dir / "assets", ignore_errors=True)
    assert checkpointing.restore_model(work)[2] is None
    with caplog.at_level("WARNING", logger="sgf_jax"):
        assert export.main(["--workdir", str(work), "--out", str(tmp_path / "art_old"),
                            "--platforms", "cpu", "--portable-only"]) == 0
    assert "has no model assets" in caplog.text
    old = artifact.load(str(tmp_path / "art_old"))
    assert old.manifest["params"] == art.manifest["params"] and old.cpu_kernels == "not in this artifact"


def test_a_config_that_changes_the_model_is_refused_in_one_line(spheres_run, tmp_path, capsys):
    """evaluate / export with an override the checkpoint's variables do not fit: exit 2 and one
    line naming the parameter, nothing written."""
    from sgf_jax import export
    from sgf_jax.evaluate import __main__ as evaluate_main

    _, run_dir, _ = spheres_run  # trained with model.graformer.hidden=16
    other = ["--config.model.graformer.hidden=8"]
    assert export.main(["--workdir", str(run_dir), "--out", str(tmp_path / "art"),
                        "--platforms", "cpu", *other]) == 2
    assert evaluate_main.main(["--workdir", str(run_dir), "--max-batches", "1", *other]) == 2
    err = capsys.readouterr().err
    assert err.count(f"error: the checkpoint in {run_dir} does not fit this config's model") == 2
    assert "Traceback" not in err  # flax's reason follows, naming the parameter (worded
    assert re.search(r'[Ff]or parameter "\w+" in "/sgf/', err), err  # otherwise before flax 0.11)
    assert not (tmp_path / "art").exists() and not list(run_dir.glob("eval_*"))


def test_an_unknown_platform_is_refused_before_anything_is_read(tmp_path, capsys):
    """jax.export lowers for a misspelt platform too ('tpu9' gave an artifact no machine runs):
    the command refuses it in one line before it reads the workdir, and so does ArtifactSpec."""
    from sgf_jax import export
    assert export.main(["--workdir", str(tmp_path / "none"), "--out", str(tmp_path / "art"),
                        "--platforms", "cpu,tpu9"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: --platforms=cpu,tpu9: expected a comma-separated list of cpu, cuda, rocm, tpu"
    with pytest.raises(ValueError, match=r"platforms \['cuda', 'gpu'\]: expected some of .*; unknown: \['gpu'\]"):
        exporter.ArtifactSpec(8, 4, 200.0, np.zeros((1, 3), int), np.zeros((1, 3), int), platforms=("cuda", "gpu"))
    assert not (tmp_path / "art").exists()


def test_evaluate_prints_its_metrics_when_an_output_cannot_be_written(spheres_run, tmp_path, capsys):
    """An output of `python -m sgf_jax.evaluate` that cannot be written (here a folder in the way
    of eval_val.png, a real OSError like a full disk's) is named in one line, exit status 1; the
    metrics are still printed and eval_val.json is still written, listing it."""
    import shutil

    from sgf_jax.evaluate import __main__ as evaluate_main

    _, run_dir, _ = spheres_run
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    (work / "eval_val.png").mkdir()
    assert evaluate_main.main(["--workdir", str(work), "--max-batches", "1"]) == 1
    out, err = capsys.readouterr()
    assert "hand V err" in out and json.loads(out.strip().splitlines()[-1])["num_frames"] == 2
    assert f"error: could not write {work / 'eval_val.png'}: Is a directory" in err, err[-2000:]
    assert "Traceback" not in err
    saved = json.load(open(work / "eval_val.json"))
    assert saved["not_written"] == {str(work / "eval_val.png"): "Is a directory"}
    assert saved["num_frames"] == 2 and sorted(os.listdir(work / "eval_val.png")) == []
    assert not [n for n in os.listdir(work) if n.startswith(".eval_val")]  # no temporary left


def test_an_export_that_cannot_be_written_leaves_the_artifact_there_as_it_was(exported, tmp_path):
    """A real write error (EFBIG under RLIMIT_FSIZE in a child process, as a full disk gives
    ENOSPC): ArtifactWriteError names the folder, the reason and the room needed; the artifact
    already there is unchanged and loads, and no staging folder is left."""
    import shutil

    out = tmp_path / "art"
    shutil.copytree(exported[0], out)
    def files():  # (not a __pycache__, which a test that loaded the artifact leaves)
        return {n: (out / n).read_bytes() for n in os.listdir(out) if (out / n).is_file()}

    before, entries = files(), sorted(os.listdir(out))
    child = ("import resource, signal, sys\n"
             "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"  # the write fails instead of killing
             f"sys.path.insert(0, {os.path.join(os.path.dirname(__file__), 'inference')!r})\n"
             "import tiny_model\n"
             "from sgf_jax.inference import exporter\n"
             f"infer, variables, hf, of = tiny_model.make({G}, seed=1)\n"
             f"spec = exporter.ArtifactSpec({G}, {G // 2}, 200.0, hf, of)\n"
             "resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))\n"
             "try:\n"
             f"    exporter.export_artifact({str(out)!r}, infer, variables, spec)\n"
             "except exporter.ArtifactWriteError as e:\n"
             "    print(e)\n"
             "    sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300,
                       cwd=os.path.dirname(os.path.dirname(__file__)))
    assert r.returncode == 3, r.stderr[-2000:]
    assert re.match(rf"the artifact could not be written in {re.escape(str(out))}: File too large "
                    rf"\(function\.jax\); it takes about \d+(\.\d)? [KM]iB\. Nothing in .* was changed", r.stdout), r.stdout
    assert files() == before and sorted(os.listdir(out)) == entries  # no .export-* folder either
    assert artifact.load(str(out)).manifest == exported[3]
    (tmp_path / "a_file").write_text("")  # a folder that cannot be made: refused before the tracing
    with pytest.raises(exporter.ArtifactWriteError, match="cannot be written in .*a_file/art: Not a directory$"):
        exporter.export_artifact(str(tmp_path / "a_file" / "art"), None, {}, None)
