"""DexYCB S1 hand-pose scores and the dex-ycb-toolkit's results file (NVlabs/dex-ycb-toolkit hpe_eval).

Results file: one line per image id (the toolkit's dataset index), "id,x1,y1,z1,...,x21,y21,z21",
64 comma-separated values, joints in mm, camera frame, DexYCB joint order (= sgf_jax canonical).
Scores: absolute, root-relative (joint 0 subtracted) and Procrustes-aligned MPJPE in mm, each with
the AUC of PCK over linspace(0, 50 mm, 100).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from sgf_jax.evaluate import metrics
from sgf_jax.io.files import atomic_write

AUC_RANGE_MM = (0.0, 50.0, 100)


def dexycb_scores(gt_mm: np.ndarray, pred_mm: np.ndarray) -> dict[str, dict[str, float]]:
    """(F, 21, 3), (F, 21, 3) mm -> {'absolute'|'root-relative'|'procrustes': {'mpjpe', 'auc'}}."""
    gt, pred = np.asarray(gt_mm, np.float64), np.asarray(pred_mm, np.float64)
    if gt.shape != pred.shape or gt.shape[1:] != (21, 3):
        raise ValueError(f"expected (frames, 21, 3) for both, got {gt.shape} and {pred.shape}")
    variants = {
        "absolute": (gt, pred),
        "root-relative": (gt - gt[:, :1], pred - pred[:, :1]),
        "procrustes": (gt, metrics.align_procrustes(gt, pred)),
    }
    out = {}
    for name, (g, p) in variants.items():
        r = metrics.pck_auc(metrics.point_errors(g, p), *AUC_RANGE_MM)
        out[name] = {"mpjpe": r.mean, "auc": r.auc}
    return out


def write_results(path: str, image_ids: Iterable[int], joints_mm: np.ndarray) -> None:
    """Write the toolkit's HPE results file: one 'id,63 numbers' line per image, mm."""
    ids = [int(i) for i in image_ids]
    joints = np.asarray(joints_mm, np.float64).reshape(len(ids), -1)
    if joints.shape[1] != 63:
        raise ValueError(f"expected 21 x 3 joints per image, got {joints.shape[1]} numbers")
    with atomic_write(path, "w") as f:
        for i, j in zip(ids, joints):
            f.write(f"{i:d}," + ",".join(f"{v:.4f}" for v in j) + "\n")


def read_results(path: str) -> dict[int, np.ndarray]:
    """Read a results file back: image id -> (21, 3) mm. Malformed lines raise with their number."""
    out = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            elems = line.strip().split(",")
            if len(elems) != 64:
                raise ValueError(f"{path}:{n}: expected 64 comma-separated values, got {len(elems)}")
            out[int(elems[0])] = np.asarray(elems[1:], np.float64).reshape(21, 3)
    return out
