"""Official HO-3D scores, submission writer and the ho3d_score command on a tiny fixture."""
import json
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from sgf_jax.evaluate import ho3d, ho3d_score
from sgf_jax.hands.joints import HO3D_TO_CANONICAL


def _fixture(n=3, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(scale=0.05, size=(n, 21, 3)) + [0, 0, -0.5]
    verts = rng.normal(scale=0.05, size=(n, 778, 3)) + [0, 0, -0.5]
    return xyz, verts


def test_perfect_prediction_scores():
    xyz, verts = _fixture()
    s = ho3d.ho3d_scores(xyz, verts, xyz, verts)
    assert list(s) == list(ho3d.SCORE_KEYS)
    for k in ("xyz_mean3d", "xyz_procrustes_al_mean3d", "xyz_scale_trans_al_mean3d", "mesh_mean3d", "mesh_al_mean3d"):
        assert s[k] == pytest.approx(0.0, abs=1e-6)
    for k in ("xyz_auc3d", "mesh_auc3d", "f_score_5", "f_al_score_15"):
        assert s[k] == pytest.approx(1.0)


def test_translated_prediction_units_cm_and_alignment():
    xyz, verts = _fixture()
    shift = np.array([0.01, 0.0, 0.0])  # 1 cm
    s = ho3d.ho3d_scores(xyz, verts, xyz + shift, verts + shift)
    assert s["xyz_mean3d"] == pytest.approx(1.0)
    assert s["mesh_mean3d"] == pytest.approx(1.0)
    assert s["xyz_procrustes_al_mean3d"] == pytest.approx(0.0, abs=1e-6)
    assert s["xyz_scale_trans_al_mean3d"] == pytest.approx(0.0, abs=1e-6)
    assert s["f_al_score_5"] == pytest.approx(1.0)


def test_non_mano_mesh_gets_official_sentinels():
    xyz, verts = _fixture()
    s = ho3d.ho3d_scores(xyz, verts, xyz, verts[:, :500])
    assert s["mesh_mean3d"] == -100.0 and s["mesh_auc3d"] == -1.0
    assert 0.0 < s["f_score_15"] <= 1.0


def test_scores_text_roundtrip():
    xyz, verts = _fixture()
    s = ho3d.ho3d_scores(xyz, verts, xyz * 1.01, verts)
    text = ho3d.format_scores(s)
    assert text.splitlines()[0].startswith("xyz_mean3d: ")
    assert ho3d.parse_scores(text) == pytest.approx(s, abs=1e-6)


def test_to_submission_frame_order_units_opengl():
    joints = np.arange(63, dtype=np.float64).reshape(21, 3) + 1000.0
    verts = np.full((778, 3), 500.0)
    xyz, v = ho3d.to_submission_frame(joints, verts)
    # canonical 1 (thumb CMC) is HO-3D 13; canonical 5 (index MCP) is HO-3D 1; tips 16..20
    np.testing.assert_allclose(xyz[13], joints[1] * [1, -1, -1] / 1000)
    np.testing.assert_allclose(xyz[1], joints[5] * [1, -1, -1] / 1000)
    np.testing.assert_allclose(xyz[16], joints[4] * [1, -1, -1] / 1000)  # thumb tip
    np.testing.assert_allclose(xyz[20], joints[20] * [1, -1, -1] / 1000)  # little tip
    np.testing.assert_allclose(v[0], [0.5, -0.5, -0.5])
    np.testing.assert_allclose(xyz[HO3D_TO_CANONICAL] * [1, -1, -1] * 1000, joints)


def test_submission_then_score_command(tmp_path):
    xyz, verts = _fixture(n=4)
    names = [f"SM1/{i:04d}" for i in range(4)]
    preds = {n: (x + [0.002, 0, 0], v) for n, x, v in zip(names, xyz, verts)}
    pred_dir, gt_dir, out_dir = tmp_path / "res", tmp_path / "ref", tmp_path / "out"
    json_path, zip_path = ho3d.write_submission(str(pred_dir), names[::-1], preds)
    with zipfile.ZipFile(zip_path) as z:
        assert z.namelist() == ["pred.json"]
    sub = json.load(open(json_path))
    np.testing.assert_allclose(sub[0][0], preds[names[-1]][0])  # written in the given order
    os.makedirs(gt_dir)
    json.dump([x.tolist() for x in xyz[::-1]], open(gt_dir / "evaluation_xyz.json", "w"))
    json.dump([v.tolist() for v in verts[::-1]], open(gt_dir / "evaluation_verts.json", "w"))
    assert ho3d_score.main([str(pred_dir), str(gt_dir), str(out_dir)]) == 0
    s = ho3d.parse_scores((out_dir / "scores.txt").read_text())
    assert s["xyz_mean3d"] == pytest.approx(0.2)  # 2 mm = 0.2 cm
    assert s["mesh_mean3d"] == pytest.approx(0.0, abs=1e-6)
    # the module runs as a command too; a missing ground-truth file is a clear error
    r = subprocess.run([sys.executable, "-m", "sgf_jax.evaluate.ho3d_score", str(pred_dir),
                        str(tmp_path / "nowhere"), str(out_dir)], capture_output=True, text=True)
    assert r.returncode == 2 and "evaluation_xyz.json not found" in r.stderr


def test_submission_refuses_bad_input(tmp_path):
    xyz, verts = _fixture(n=1)
    with pytest.raises(ValueError, match="no prediction"):
        ho3d.write_submission(str(tmp_path), ["A/0000", "A/0001"], {"A/0000": (xyz[0], verts[0])})
    with pytest.raises(ValueError, match="OpenCV"):
        ho3d.write_submission(str(tmp_path), ["A/0000"], {"A/0000": (-xyz[0], -verts[0])})
    with pytest.raises(ValueError, match="778"):
        ho3d.write_submission(str(tmp_path), ["A/0000"], {"A/0000": (xyz[0], verts[0, :10])})
