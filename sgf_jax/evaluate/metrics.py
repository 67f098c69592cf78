"""Metric building blocks over numpy arrays (no jax): errors, PCK / AUC, alignments, F-score, IoU.

Conventions: point arrays are (..., N, 3) in one unit (mm or m, the caller's choice); errors come
back in the same unit. Ground truth is always the first argument, as in the official scripts.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.integrate import trapezoid  # numpy's own is numpy >= 2 only
from scipy.spatial import cKDTree


def point_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Euclidean distance per point: (..., N, 3), (..., N, 3) -> (..., N)."""
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    if gt.shape != pred.shape or gt.shape[-1] != 3:
        raise ValueError(f"expected two (..., N, 3) arrays of one shape, got {gt.shape} and {pred.shape}")
    return np.linalg.norm(pred - gt, axis=-1)


def mean_error(gt: np.ndarray, pred: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean Euclidean distance over all points and frames (the paper's J err / V err, before units).

    valid: optional boolean (...,) per frame or (..., N) per point; invalid ones are left out.
    """
    err = point_errors(gt, pred)
    if valid is None:
        return float(err.mean()) if err.size else float("nan")
    valid = np.broadcast_to(np.asarray(valid, bool).reshape(valid.shape + (1,) * (err.ndim - np.ndim(valid))), err.shape)
    return float(err[valid].mean()) if valid.any() else float("nan")


def paper_error_cm(gt_mm: np.ndarray, pred_mm: np.ndarray, valid: np.ndarray | None = None) -> float:
    """The paper's J err / V err: mean Euclidean distance in cm, from millimetre inputs."""
    return mean_error(gt_mm, pred_mm, valid) / 10.0


class PCKResult(NamedTuple):
    """Official EvalUtil.get_measures outputs (FreiHAND / HO-3D / DexYCB share it).

    mean: mean over keypoints of each keypoint's mean error; median: same with medians;
    auc: mean over keypoints of trapz(pck_k, t) / trapz(1, t); pck: (T,) mean PCK curve;
    thresholds: (T,).
    """

    mean: float
    median: float
    auc: float
    pck: np.ndarray
    thresholds: np.ndarray


def pck_auc(errors: np.ndarray, val_min: float, val_max: float, steps: int,
            valid: np.ndarray | None = None) -> PCKResult:
    """Per-keypoint PCK (err <= t) and its normalised area, averaged over keypoints.

    errors: (F, K) distances of K keypoints over F frames; valid: optional (F, K) bool.
    Keypoints never valid are skipped, as in the official EvalUtil.
    """
    errors = np.asarray(errors, np.float64)
    if errors.ndim != 2:
        raise ValueError(f"errors must be (frames, keypoints), got shape {errors.shape}")
    valid = np.ones(errors.shape, bool) if valid is None else np.asarray(valid, bool)
    t = np.linspace(val_min, val_max, steps)
    norm = trapezoid(np.ones_like(t), t)
    means, medians, aucs, curves = [], [], [], []
    for k in range(errors.shape[1]):
        e = errors[valid[:, k], k]
        if e.size == 0:
            continue
        pck = (e[None, :] <= t[:, None]).mean(axis=1)
        means.append(e.mean())
        medians.append(np.median(e))
        curves.append(pck)
        aucs.append(trapezoid(pck, t) / norm)
    if not means:
        raise ValueError("no valid keypoints to score")
    return PCKResult(float(np.mean(means)), float(np.mean(medians)), float(np.mean(aucs)),
                     np.mean(curves, axis=0), t)


class Similarity(NamedTuple):
    """A similarity transform found by Procrustes: x -> ((x - t_pred) @ R.T) * s * s_gt + t_gt."""

    rotation: np.ndarray  # (..., 3, 3) orthogonal, det may be -1 (reflections allowed)
    scale: np.ndarray     # (...,) sum of singular values of the normalised cross-covariance
    s_gt: np.ndarray      # (...,) Frobenius norm of the centred ground truth (+1e-8)
    s_pred: np.ndarray    # (...,) Frobenius norm of the centred prediction (+1e-8)
    t_gt: np.ndarray      # (..., 3) ground-truth centroid
    t_pred: np.ndarray    # (..., 3) prediction centroid


def procrustes_fit(gt: np.ndarray, pred: np.ndarray) -> Similarity:
    """Official align_w_scale's fit, batched: centre, divide by the Frobenius norm, orthogonal
    Procrustes (R = U V^T of svd(gt_n^T pred_n), no det correction, so reflections are allowed).

    gt, pred: (..., N, 3).
    """
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    t_gt, t_pred = gt.mean(-2), pred.mean(-2)
    g, p = gt - t_gt[..., None, :], pred - t_pred[..., None, :]
    s_gt = np.linalg.norm(g, axis=(-2, -1)) + 1e-8
    s_pred = np.linalg.norm(p, axis=(-2, -1)) + 1e-8
    g, p = g / s_gt[..., None, None], p / s_pred[..., None, None]
    u, sv, vt = np.linalg.svd(np.swapaxes(g, -1, -2) @ p)  # (..., 3, 3) cross-covariance
    return Similarity(u @ vt, sv.sum(-1), s_gt, s_pred, t_gt, t_pred)


def apply_similarity(points: np.ndarray, tf: Similarity) -> np.ndarray:
    """Apply a fit to the prediction it was fitted on, (..., N, 3) (official align_w_scale)."""
    points = np.asarray(points, np.float64)
    x = (points - tf.t_pred[..., None, :]) / tf.s_pred[..., None, None]
    x = x @ np.swapaxes(tf.rotation, -1, -2)
    return x * (tf.scale * tf.s_gt)[..., None, None] + tf.t_gt[..., None, :]


def apply_similarity_to_other(points: np.ndarray, tf: Similarity) -> np.ndarray:
    """Apply a joint fit to another point set (..., M, 3) as the official align_by_trafo does
    (used for non-MANO meshes): centred on the set's own mean, rotated, multiplied by
    scale * s_gt but, unlike apply_similarity, never divided by s_pred; shifted by t_gt - t_pred
    and the set's mean. Reproduced as published, quirk included.
    """
    points = np.asarray(points, np.float64)
    own = points.mean(-2, keepdims=True)
    x = (points - own) @ np.swapaxes(tf.rotation, -1, -2)
    return x * (tf.scale * tf.s_gt)[..., None, None] + (tf.t_gt - tf.t_pred)[..., None, :] + own


def align_procrustes(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """pred (..., N, 3) aligned onto gt by similarity Procrustes (official align_w_scale)."""
    return apply_similarity(pred, procrustes_fit(gt, pred))


def align_scale_translation(gt: np.ndarray, pred: np.ndarray, root: int = 0, scale_to: int = 4) -> np.ndarray:
    """Official align_sc_tr: rescale pred so |p[scale_to] - p[root]| matches gt's, then move the
    root onto gt's root. The HO-3D script uses HO-3D joint order, root 0 (wrist), scale_to 4 (the
    middle-finger MCP). A zero predicted bone length leaves pred unscaled before the gt scale.

    gt, pred: (..., 21, 3).
    """
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    s = np.linalg.norm(pred[..., scale_to, :] - pred[..., root, :], axis=-1)
    s = np.where(s > 0, s, 1.0)
    s_gt = np.linalg.norm(gt[..., scale_to, :] - gt[..., root, :], axis=-1)
    p = pred / s[..., None, None] * s_gt[..., None, None]
    return p - p[..., root:root + 1, :] + gt[..., root:root + 1, :]


def nearest_distances(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance of each gt point to its nearest prediction (M,), of each prediction to gt (N,))."""
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    return cKDTree(pred).query(gt)[0], cKDTree(gt).query(pred)[0]


def fscore(gt: np.ndarray, pred: np.ndarray, threshold: float, distances=None) -> tuple[float, float, float]:
    """F-score of two point sets (M, 3), (N, 3) at a distance threshold (strict <, official).

    Returns (f, precision, recall) with the official script's naming: precision = share of gt
    points with a prediction closer than the threshold, recall = share of predicted points with
    a gt point closer than it. Empty sets score 0. distances: nearest_distances(gt, pred), to
    reuse them across thresholds.
    """
    if len(gt) == 0 or len(pred) == 0:
        return 0.0, 0.0, 0.0
    d_gt, d_pred = nearest_distances(gt, pred) if distances is None else distances
    precision = float((d_gt < threshold).mean())
    recall = float((d_pred < threshold).mean())
    f = 2 * recall * precision / (recall + precision) if recall + precision > 0 else 0.0
    return f, precision, recall


def voxel_iou(pred: np.ndarray, gt: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Intersection over union per sample of occupancy grids (B, X, Y, Z[, C]) -> (B[, C]).

    pred: probabilities (occupied where > threshold) or booleans; gt: {0, 1} or booleans.
    Two empty grids have IoU 1.
    """
    pred = np.asarray(pred)
    p = pred if pred.dtype == bool else pred > threshold
    g = np.asarray(gt).astype(bool)
    if p.shape != g.shape:
        raise ValueError(f"prediction grid {p.shape} and target grid {g.shape} differ")
    axes = (1, 2, 3)
    inter = np.logical_and(p, g).sum(axes)
    union = np.logical_or(p, g).sum(axes)
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)
