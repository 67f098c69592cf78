"""python -m sgf_jax.infer on synthetic depth frames: the 4 files, and bad inputs reported per frame."""
import json
import os
import sys

import numpy as np
import pytest

from sgf_jax.inference import exporter, frames, predict
from sgf_jax.io import images
from sgf_jax import infer

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "inference"))
import tiny_model  # noqa: E402

H, W, F = 48, 64, 60.0
INTRINSICS = f"{F},{F},{W / 2},{H / 2}"


def synthetic_depth(z0=500.0, radius=60.0):
    """A sphere of `radius` mm at depth z0 in front of a wall at 1500 mm, (H, W) mm."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = (u - W / 2) / F, (v - H / 2) / F  # ray directions (x, y, 1)
    a = x * x + y * y + 1
    b = -2 * z0
    disc = b * b - 4 * a * (z0 * z0 - radius * radius)
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    return np.where(np.isfinite(t), t, 1500.0).astype(np.float32)


@pytest.fixture(autouse=True)
def cache_dirs(monkeypatch):
    """The compilation-cache directory each infer.main call asks for, none of them enabled (a
    persistent XLA cache would outlive the test in this process)."""
    from sgf_jax import runtime
    asked = []
    monkeypatch.setattr(runtime, "enable_compilation_cache", asked.append)
    return asked


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("model"))
    infer_fn, variables, hf, of = tiny_model.make(8)
    exporter.export_artifact(out, infer_fn, variables, exporter.ArtifactSpec(8, 4, 200.0, hf, of))
    return out


def test_estimate_center_finds_the_near_blob():
    depth = synthetic_depth()
    K = frames.intrinsics_matrix(INTRINSICS)
    c = frames.estimate_center(depth, K, 200.0)
    assert np.allclose(c.xyz[:2], 0.0, atol=3.0)
    assert 440.0 < c.xyz[2] < 560.0  # near the sphere (centre 500 mm), not the wall
    assert "estimated from depth" in c.how


def test_folder_of_frames_good_and_bad(model_dir, tmp_path):
    src = tmp_path / "frames"
    src.mkdir()
    depth = synthetic_depth()
    np.save(src / "a_npy.npy", depth)
    images.write_uint16_depth(src / "a_npy.png", depth)  # the same name, another file: out/a_npy_2
    images.write_ho3d_depth(src / "b_ho3d.png", depth)
    images.write_uint16_depth(src / "c_mm16.png", depth)
    (src / "d_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    images.write_uint16_depth(src / "e_small.png", depth[:20, :30])
    np.save(src / "f_empty.npy", np.zeros((H, W), np.float32))
    np.save(src / "g_negative.npy", -depth)
    out = tmp_path / "out"
    summary = predict.run(model_dir, str(src), INTRINSICS, str(out), progress=False)
    assert [os.path.basename(p) for p in summary["ok"]] == ["a_npy.npy", "a_npy.png", "b_ho3d.png",
                                                             "c_mm16.png"]
    failed = {os.path.basename(k): v for k, v in summary["failed"].items()}
    assert "corrupt or truncated" in failed["d_corrupt.png"]
    assert "expected 64x48" in failed["e_small.png"]
    assert "no valid depth" in failed["f_empty.npy"]
    assert "no valid depth (every pixel is 0, negative or not finite)" in failed["g_negative.npy"]
    assert json.load(open(out / "a_npy_2" / "joints.json"))["frame"] == str(src / "a_npy.png")
    for name in ("a_npy", "a_npy_2", "b_ho3d", "c_mm16"):
        assert sorted(os.listdir(out / name)) == ["hand.ply", "joints.json", "object.ply", "preview.png"]
    rec = json.load(open(out / "a_npy" / "joints.json"))
    assert rec["center_source"].startswith("estimated from depth")
    assert len(rec["hand_joints_mm"]) == 21 and rec["units"].startswith("mm")
    import trimesh
    mesh = trimesh.load(out / "b_ho3d" / "hand.ply", process=False)
    assert mesh.vertices.shape == (6, 3) and mesh.faces.shape == (3, 3)


def test_command_line_center_and_errors(model_dir, tmp_path, capsys):
    frame = tmp_path / "f.npy"
    np.save(frame, synthetic_depth())
    out = tmp_path / "o"
    assert infer.main(["--model", model_dir, "--depth", str(frame), "--intrinsics", INTRINSICS,
                       "--center", "0,0,520", "--out", str(out)]) == 0
    assert json.load(open(out / "f" / "joints.json"))["center_source"] == "given (--center)"
    # a crop with no points: the center is far from every depth point
    assert infer.main(["--model", model_dir, "--depth", str(frame), "--intrinsics", INTRINSICS,
                       "--center", "0,0,3000", "--out", str(out), "--no-preview"]) == 1
    assert "holds 0 depth points" in capsys.readouterr().err
    # an --out under a file: named before the model is loaded
    assert infer.main(["--model", model_dir, "--depth", str(frame), "--intrinsics", INTRINSICS,
                       "--out", str(frame / "out")]) == 2
    assert capsys.readouterr().err.strip() == f"error: --out {frame / 'out'}: {frame} is a file, not a folder"
    # a misspelt flag value: one error before the model is loaded, not a failure of each frame
    assert infer.main(["--model", str(tmp_path / "no_model"), "--depth", str(frame), "--intrinsics",
                       INTRINSICS, "--depth-format", "jpg", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == ("error: --depth-format: expected one of auto, ho3d, "
                                               "mm16, npy, got 'jpg'")
    # missing intrinsics
    assert infer.main(["--model", model_dir, "--depth", str(frame), "--out", str(out)]) == 2
    assert "--intrinsics fx,fy,cx,cy (pixels) is required" in capsys.readouterr().err
    # principal point outside the image: intrinsics of another resolution
    assert infer.main(["--model", model_dir, "--depth", str(frame), "--intrinsics", "60,60,320,240",
                       "--out", str(out)]) == 1
    assert "principal point" in capsys.readouterr().err


def test_compilation_cache_default_and_off(model_dir, tmp_path, cache_dirs):
    """infer keeps XLA's compiled model where training keeps its programs (a second run skips the
    compile); --compilation-cache= turns it off, another folder moves it."""
    from sgf_jax import runtime
    frame = tmp_path / "f.npy"
    np.save(frame, synthetic_depth())
    args = ["--model", model_dir, "--depth", str(frame), "--intrinsics", INTRINSICS, "--no-preview"]
    assert infer.main([*args, "--out", str(tmp_path / "a")]) == 0
    assert infer.main([*args, "--out", str(tmp_path / "b"), "--compilation-cache="]) == 0
    assert infer.main([*args, "--out", str(tmp_path / "c"), "--compilation-cache", str(tmp_path / "x")]) == 0
    assert [runtime.compilation_cache_dir(d) for d in cache_dirs] == [runtime.cache_root() / "xla", None,
                                                                       tmp_path / "x"]


def test_artifact_of_another_version_is_refused(model_dir, tmp_path, capsys):
    import shutil
    d = tmp_path / "old"
    shutil.copytree(model_dir, d)
    m = json.load(open(d / "manifest.json"))
    m["format_version"] = 0
    json.dump(m, open(d / "manifest.json", "w"))
    frame = tmp_path / "f.npy"
    np.save(frame, synthetic_depth())
    assert infer.main(["--model", str(d), "--depth", str(frame), "--intrinsics", INTRINSICS, "--out",
                       str(tmp_path / "o")]) == 2
    assert "artifact format version 0" in capsys.readouterr().err


def test_frames_in_batches_match_one_at_a_time(model_dir, tmp_path, monkeypatch, capsys):
    """Batched model calls (InferSettings.batch_size; the last batch padded to a power of two) write
    the same meshes and joints as one frame per call; a bad frame in the middle drops out of its
    batch only; --batch-size 0 is refused."""
    from sgf_jax.inference import artifact
    src = tmp_path / "frames"
    src.mkdir()
    for i, z0 in enumerate((480.0, 500.0, 520.0, 540.0, 560.0)):
        np.save(src / f"f{i}.npy", synthetic_depth(z0=z0))
    np.save(src / "f2b_empty.npy", np.zeros((H, W), np.float32))  # sorts between f2 and f3
    sizes = []
    call = artifact.Artifact.__call__
    monkeypatch.setattr(artifact.Artifact, "__call__",
                        lambda self, vp, vs, c, cube=None: sizes.append(len(vp)) or call(self, vp, vs, c, cube))

    def joints(out, batch_size):
        summary = predict.run(model_dir, str(src), INTRINSICS, str(out),
                              predict.InferSettings(preview=False, batch_size=batch_size), progress=False)
        assert [os.path.basename(p) for p in summary["ok"]] == [f"f{i}.npy" for i in range(5)]
        assert list(summary["failed"]) == [str(src / "f2b_empty.npy")]
        return {i: json.load(open(out / f"f{i}" / "joints.json")) for i in range(5)}

    one = joints(tmp_path / "one", 1)
    assert sizes == [1] * 5
    assert np.abs(np.subtract(one[0]["hand_joints_mm"], one[4]["hand_joints_mm"])).max() > 1.0  # frames differ
    sizes.clear()
    two = joints(tmp_path / "two", 2)
    assert sizes == [2, 2, 1]
    sizes.clear()
    eight = joints(tmp_path / "eight", 8)
    assert sizes == [8]  # 5 frames padded to 8
    import trimesh
    for i in range(5):
        for other in (two, eight):
            assert other[i]["center_mm"] == one[i]["center_mm"]
            np.testing.assert_allclose(other[i]["hand_joints_mm"], one[i]["hand_joints_mm"], atol=1e-3)
        for name in ("hand.ply", "object.ply"):
            a = trimesh.load(tmp_path / "one" / f"f{i}" / name, process=False).vertices
            b = trimesh.load(tmp_path / "eight" / f"f{i}" / name, process=False).vertices
            np.testing.assert_allclose(a, b, atol=1e-3)
    with pytest.raises(ValueError, match="batch size"):
        predict.InferSettings(batch_size=0)
    assert infer.main(["--model", model_dir, "--depth", str(src), "--intrinsics", INTRINSICS,
                       "--out", str(tmp_path / "x"), "--batch-size", "0"]) == 2
    assert "--batch-size must be a positive integer" in capsys.readouterr().err


def test_a_hand_only_model_writes_no_object_mesh(tmp_path):
    """An artifact without object vertices (the hand_only ablation) still writes the hand, its
    joints (the mesh's and PoseNet's) and the picture."""
    infer_fn, variables, hf, of = tiny_model.make(8)

    def hand_only(v, a, b):
        out = dict(infer_fn(v, a, b))
        out["hand_joints_posenet"] = out["hand_joints"] + 0.01
        del out["obj_verts"]
        return out

    model = str(tmp_path / "model")
    exporter.export_artifact(model, hand_only, variables, exporter.ArtifactSpec(8, 4, 200.0, hf, of))
    np.save(tmp_path / "f.npy", synthetic_depth())
    summary = predict.run(model, str(tmp_path / "f.npy"), INTRINSICS, str(tmp_path / "out"),
                          progress=False)
    assert len(summary["ok"]) == 1 and not summary["failed"], summary
    assert sorted(os.listdir(tmp_path / "out" / "f")) == ["hand.ply", "joints.json", "preview.png"]
    rec = json.load(open(tmp_path / "out" / "f" / "joints.json"))
    assert len(rec["hand_joints_mm"]) == len(rec["hand_joints_posenet_mm"]) == 21


def test_each_frame_reads_its_own_intrinsics_from_ho3d_or_dexycb_files(model_dir, tmp_path):
    """--intrinsics ho3d / dexycb: every frame's K from the dataset's files beside it (recorded in
    joints.json); a frame whose file is missing fails alone, naming the file."""
    import pickle

    depth = synthetic_depth()
    cams = {"SEQA": (F, W / 2), "SEQB": (1.5 * F, W / 2 + 4)}  # (focal, cx) per sequence
    for seq, (f, cx) in cams.items():
        os.makedirs(tmp_path / "ho3d" / seq / "depth")
        os.makedirs(tmp_path / "ho3d" / seq / "meta")
        images.write_ho3d_depth(tmp_path / "ho3d" / seq / "depth" / "0000.png", depth)
        with open(tmp_path / "ho3d" / seq / "meta" / "0000.pkl", "wb") as fh:
            pickle.dump({"camMat": np.array([[f, 0, cx], [0, f, H / 2], [0, 0, 1]])}, fh, protocol=2)
    images.write_ho3d_depth(tmp_path / "ho3d" / "SEQB" / "depth" / "0001.png", depth)  # no meta
    summary = predict.run(model_dir, str(tmp_path / "ho3d" / "*" / "depth" / "*.png"), "ho3d",
                          str(tmp_path / "out_ho3d"), progress=False)
    assert [os.path.relpath(p, tmp_path / "ho3d") for p in summary["ok"]] == [
        "SEQA/depth/0000.png", "SEQB/depth/0000.png"]
    (bad, why), = summary["failed"].items()
    assert bad.endswith("SEQB/depth/0001.png") and "meta/0001.pkl" in why
    recs = [json.load(open(tmp_path / "out_ho3d" / name / "joints.json"))
            for name in ("SEQA/depth/0000", "SEQB/depth/0000")]  # below the frames' common folder
    assert [r["intrinsics_px"] for r in recs] == [[f, f, cx, H / 2] for f, cx in cams.values()]
    assert abs(recs[0]["center_mm"][2] - recs[1]["center_mm"][2]) < 1.0  # same depths ...
    assert recs[0]["center_mm"][0] != pytest.approx(recs[1]["center_mm"][0], abs=1.0)  # ... other rays

    root = tmp_path / "dex"
    for serial, f in (("111", F), ("222", 2 * F)):
        os.makedirs(root / "subj" / "seq" / serial)
        images.write_uint16_depth(root / "subj" / "seq" / serial / "aligned_depth_to_color_000000.png",
                                  depth)
        os.makedirs(root / "calibration" / "intrinsics", exist_ok=True)
        (root / "calibration" / "intrinsics" / f"{serial}_640x480.yml").write_text(
            f"color:\n  fx: {f}\n  fy: {f}\n  ppx: {W / 2}\n  ppy: {H / 2}\n")
    os.makedirs(root / "subj" / "seq" / "333")
    images.write_uint16_depth(root / "subj" / "seq" / "333" / "aligned_depth_to_color_000000.png", depth)
    summary = predict.run(model_dir, str(root / "subj" / "seq" / "*" / "*.png"), "dexycb",
                          str(tmp_path / "out_dex"), progress=False)
    (bad, why), = summary["failed"].items()
    assert len(summary["ok"]) == 2 and bad.endswith("333/aligned_depth_to_color_000000.png")
    assert "333_640x480.yml not found" in why
    fxs = sorted(json.load(open(tmp_path / "out_dex" / n / "joints.json"))["intrinsics_px"][0]
                 for n in ("111/aligned_depth_to_color_000000", "222/aligned_depth_to_color_000000"))
    assert fxs == [F, 2 * F]


def test_a_full_disk_stops_the_run_and_leaves_no_partial_file(model_dir, tmp_path):
    """A real write error (EFBIG under RLIMIT_FSIZE, as a full disk or quota gives ENOSPC /
    EDQUOT) while writing the first frame's preview: no partial file is left, the files written
    before it are whole, the run stops there (the rest would fail the same way) and says which
    frames were not attempted, exit status 1."""
    import subprocess

    import trimesh

    src = tmp_path / "frames"
    src.mkdir()
    for name in ("a", "b", "c", "d"):
        np.save(src / f"{name}.npy", synthetic_depth())
    args = ["--model", model_dir, "--depth", str(src), "--intrinsics", INTRINSICS, "--batch-size", "2",
            "--compilation-cache", ""]
    # the sizes of a frame's files without its preview: the limit lets them through, not the PNG
    assert infer.main(args + ["--out", str(tmp_path / "probe"), "--no-preview"]) == 0
    limit = max(os.path.getsize(tmp_path / "probe" / "a" / f) for f in os.listdir(tmp_path / "probe" / "a")) + 1024
    out = tmp_path / "out"
    child = ("import resource, signal, sys\n"
             "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"  # the write fails instead of killing
             f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n"
             "from sgf_jax import infer\n"
             f"sys.exit(infer.main({args + ['--out', str(out)]!r}))\n")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300,
                       cwd=os.path.dirname(os.path.dirname(__file__)))
    assert r.returncode == 1, r.stderr[-2000:]
    assert "error: stopped, the disk is full" in r.stderr and "preview.png" in r.stderr, r.stderr[-2000:]
    assert "3 frame(s) not attempted" in r.stderr, r.stderr[-2000:]
    assert sorted(os.listdir(out / "a")) == ["hand.ply", "joints.json", "object.ply"]  # no partial PNG
    assert trimesh.load(out / "a" / "hand.ply", process=False).vertices.shape == (6, 3)
    assert json.load(open(out / "a" / "joints.json")) == json.load(open(tmp_path / "probe" / "a" / "joints.json"))
    assert sorted(os.listdir(out)) == ["a", "summary.json"]
    summary = json.load(open(out / "summary.json"))
    assert [os.path.basename(p) for p in summary["not_attempted"]] == ["b.npy", "c.npy", "d.npy"]
    assert "File too large" in summary["failed"][str(src / "a.npy")]
