"""Metric functions against small hand-computed cases."""
import numpy as np
import pytest
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.transform import Rotation

from sgf_jax.evaluate import metrics


def test_point_errors_and_paper_error():
    gt = np.zeros((1, 2, 3))
    pred = np.array([[[30.0, 40.0, 0.0], [0.0, 0.0, 10.0]]])  # 50 mm and 10 mm
    np.testing.assert_allclose(metrics.point_errors(gt, pred), [[50.0, 10.0]])
    assert metrics.paper_error_cm(gt, pred) == pytest.approx(3.0)  # mean 30 mm = 3 cm
    assert metrics.mean_error(gt, pred, valid=np.array([[True, False]])) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="one shape"):
        metrics.point_errors(gt, pred[:, :1])


def test_pck_auc_perfect_and_constant():
    perfect = metrics.pck_auc(np.zeros((4, 21)), 0.0, 0.05, 100)
    assert perfect.auc == pytest.approx(1.0) and perfect.mean == 0.0
    # every error 25 mm: PCK jumps 0 -> 1 between thresholds 49 and 50 of 100, area exactly 1/2
    half = metrics.pck_auc(np.full((3, 5), 0.025), 0.0, 0.05, 100)
    assert half.auc == pytest.approx(0.5) and half.mean == pytest.approx(0.025)
    # <= counts a hit at the threshold itself: an error equal to the top threshold is correct
    assert metrics.pck_auc(np.full((1, 1), 0.05), 0.0, 0.05, 100).pck[-1] == 1.0
    # mean over keypoints of per-keypoint means, invalid points skipped
    r = metrics.pck_auc(np.array([[1.0, 3.0], [3.0, 100.0]]), 0, 1, 5,
                        valid=np.array([[True, True], [True, False]]))
    assert r.mean == pytest.approx((2.0 + 3.0) / 2)


def test_procrustes_recovers_rotated_scaled_reflected_copy():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(3, 21, 3))
    rot = Rotation.random(3, random_state=1).as_matrix()
    reflect = np.diag([1.0, 1.0, -1.0])
    pred = 2.5 * gt @ (rot @ reflect).transpose(0, 2, 1) + np.array([1.0, -2.0, 3.0])
    aligned = metrics.align_procrustes(gt, pred)
    np.testing.assert_allclose(aligned, gt, atol=1e-6)
    fit = metrics.procrustes_fit(gt, pred)
    assert np.allclose(np.linalg.det(fit.rotation), -1.0)  # reflection kept, no det correction


def test_procrustes_matches_scipy_reference_on_noise():
    rng = np.random.default_rng(3)
    gt, pred = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    g, p = gt - gt.mean(0), pred - pred.mean(0)
    sg, sp = np.linalg.norm(g) + 1e-8, np.linalg.norm(p) + 1e-8
    r, s = orthogonal_procrustes(g / sg, p / sp)
    ref = (p / sp) @ r.T * s * sg + gt.mean(0)
    np.testing.assert_allclose(metrics.align_procrustes(gt, pred), ref, atol=1e-10)


def test_scale_translation_alignment():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(2, 21, 3))
    pred = 3.0 * gt + np.array([5.0, 0.0, -1.0])
    np.testing.assert_allclose(metrics.align_scale_translation(gt, pred), gt, atol=1e-12)
    # only the wrist -> joint 4 length sets the scale, so a rotated copy keeps its rotation
    rot = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    out = metrics.align_scale_translation(gt, gt @ rot.T)
    np.testing.assert_allclose(out[:, 0], gt[:, 0])
    np.testing.assert_allclose(np.linalg.norm(out[:, 4] - out[:, 0], axis=-1),
                               np.linalg.norm(gt[:, 4] - gt[:, 0], axis=-1))


def test_fscore_cases():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert metrics.fscore(pts, pts, 0.005)[0] == 1.0
    shifted = pts + [0.01, 0, 0]  # 1 cm away: miss at 5 mm, hit at 15 mm
    assert metrics.fscore(pts, shifted, 0.005)[0] == 0.0
    assert metrics.fscore(pts, shifted, 0.015)[0] == 1.0
    # one prediction on one of two gt points: precision 1/2, recall 1, F = 2/3
    f, precision, recall = metrics.fscore(pts[:2], pts[:1], 0.005)
    assert (precision, recall) == (0.5, 1.0) and f == pytest.approx(2 / 3)
    # strict <: a distance equal to the threshold is a miss
    assert metrics.fscore(pts[:1], pts[:1] + [0.25, 0, 0], 0.25)[0] == 0.0
    assert metrics.fscore(pts[:0], pts, 0.01) == (0.0, 0.0, 0.0)


def test_voxel_iou():
    gt = np.zeros((2, 4, 4, 4), np.uint8)
    gt[0, :2] = 1  # 32 cells
    pred = np.zeros((2, 4, 4, 4), np.float32)
    pred[0, 1:3] = 0.9  # 32 cells, 16 shared -> 16 / 48
    np.testing.assert_allclose(metrics.voxel_iou(pred, gt), [16 / 48, 1.0])
    with pytest.raises(ValueError, match="differ"):
        metrics.voxel_iou(pred[:, :2], gt)
