"""HO-3D official scores and the challenge submission format (SPEC 8; shreyashampali/ho3d eval.py).

Submission: pred.json = [xyz_list, verts_list], one 21x3 joint array (HO-3D joint order) and one
778x3 vertex array per evaluation frame, in evaluation.txt order, metres, OpenGL camera frame
(objects at negative z). scores.txt: the official keys, errors in cm, AUCs and F-scores in [0, 1].
"""
from __future__ import annotations

import json
import os
import zipfile
from typing import Sequence

import numpy as np

from sgf_jax.evaluate import metrics
from sgf_jax.hands.joints import CANONICAL_TO_HO3D
from sgf_jax.io.files import atomic_write, write_text_atomic

OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])

F_THRESHOLDS_M = (0.005, 0.015)
AUC_RANGE_M = (0.0, 0.05, 100)
MANO_VERTS = 778

# Keys in the order the official script writes them.
SCORE_KEYS = (
    "xyz_mean3d", "xyz_auc3d", "xyz_procrustes_al_mean3d", "xyz_procrustes_al_auc3d",
    "xyz_scale_trans_al_mean3d", "xyz_scale_trans_al_auc3d",
    "mesh_mean3d", "mesh_auc3d", "mesh_al_mean3d", "mesh_al_auc3d",
    "f_score_5", "f_al_score_5", "f_score_15", "f_al_score_15",
)


def _check(name: str, a: np.ndarray, n: int | None) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim != 3 or a.shape[-1] != 3 or (n is not None and a.shape[1] != n):
        want = f"(frames, {n}, 3)" if n else "(frames, V, 3)"
        raise ValueError(f"{name}: expected {want}, got shape {a.shape}")
    return a


def ho3d_scores(gt_xyz, gt_verts, pred_xyz, pred_verts) -> dict[str, float]:
    """The official HO-3D scores over arrays (metres in, cm / fractions out, official keys).

    gt_xyz, pred_xyz: (F, 21, 3) HO-3D joint order; gt_verts: (F, 778, 3); pred_verts: (F, V, 3).
    If V != 778 the mesh errors are the official sentinel (-1, times 100 for the means, as
    written by the official script) and aligned vertices reuse the joints' Procrustes fit.
    """
    gt_xyz, pred_xyz = _check("gt_xyz", gt_xyz, 21), _check("pred_xyz", pred_xyz, 21)
    gt_verts, pred_verts = _check("gt_verts", gt_verts, None), _check("pred_verts", pred_verts, None)
    n = len(gt_xyz)
    if not (len(pred_xyz) == len(gt_verts) == len(pred_verts) == n):
        raise ValueError(f"frame counts differ: gt_xyz {n}, gt_verts {len(gt_verts)}, "
                         f"pred_xyz {len(pred_xyz)}, pred_verts {len(pred_verts)}")
    is_mano = pred_verts.shape[1] == gt_verts.shape[1]
    lo, hi, steps = AUC_RANGE_M

    def measures(gt, pred):
        return metrics.pck_auc(metrics.point_errors(gt, pred), lo, hi, steps)

    out: dict[str, float] = {}
    xyz_al = metrics.align_procrustes(gt_xyz, pred_xyz)
    for key, pred in (("xyz", pred_xyz), ("xyz_procrustes_al", xyz_al),
                      ("xyz_scale_trans_al", metrics.align_scale_translation(gt_xyz, pred_xyz, 0, 4))):
        r = measures(gt_xyz, pred)
        out[f"{key}_mean3d"], out[f"{key}_auc3d"] = r.mean * 100.0, r.auc

    if is_mano:
        verts_al = metrics.align_procrustes(gt_verts, pred_verts)
        r, ra = measures(gt_verts, pred_verts), measures(gt_verts, verts_al)
        out["mesh_mean3d"], out["mesh_auc3d"] = r.mean * 100.0, r.auc
        out["mesh_al_mean3d"], out["mesh_al_auc3d"] = ra.mean * 100.0, ra.auc
    else:
        verts_al = metrics.apply_similarity_to_other(pred_verts, metrics.procrustes_fit(gt_xyz, pred_xyz))
        out["mesh_mean3d"], out["mesh_auc3d"] = -100.0, -1.0
        out["mesh_al_mean3d"], out["mesh_al_auc3d"] = -100.0, -1.0

    d = [metrics.nearest_distances(g, p) for g, p in zip(gt_verts, pred_verts)]
    da = [metrics.nearest_distances(g, p) for g, p in zip(gt_verts, verts_al)]
    for t in F_THRESHOLDS_M:
        f = [metrics.fscore(g, p, t, dist)[0] for g, p, dist in zip(gt_verts, pred_verts, d)]
        fa = [metrics.fscore(g, p, t, dist)[0] for g, p, dist in zip(gt_verts, verts_al, da)]
        out[f"f_score_{round(t * 1000)}"] = float(np.mean(f))
        out[f"f_al_score_{round(t * 1000)}"] = float(np.mean(fa))
    return {k: float(out[k]) for k in SCORE_KEYS}


def format_scores(scores: dict[str, float]) -> str:
    """scores.txt text: one 'key: %f' line per official key, in the official order."""
    missing = [k for k in SCORE_KEYS if k not in scores]
    if missing:
        raise KeyError(f"scores lack the official keys {missing}")
    return "".join(f"{k}: {scores[k]:f}\n" for k in SCORE_KEYS)


def parse_scores(text: str) -> dict[str, float]:
    """Inverse of format_scores."""
    out = {}
    for line in text.splitlines():
        if line.strip():
            key, value = line.split(":", 1)
            out[key.strip()] = float(value)
    return out


def to_submission_frame(joints_mm: np.ndarray, verts_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sgf_jax outputs -> HO-3D submission arrays.

    joints_mm: (..., 21, 3) canonical order, OpenCV camera frame, mm; verts_mm: (..., 778, 3).
    Returns (xyz (..., 21, 3), verts (..., 778, 3)) in HO-3D joint order, OpenGL frame, metres.
    """
    joints_mm, verts_mm = np.asarray(joints_mm, np.float64), np.asarray(verts_mm, np.float64)
    xyz = joints_mm[..., CANONICAL_TO_HO3D, :] @ OPENGL_FROM_OPENCV / 1000.0
    return xyz, verts_mm @ OPENGL_FROM_OPENCV / 1000.0


def read_frame_list(path: str) -> list[str]:
    """evaluation.txt -> ['SEQ/NNNN', ...] (the submission order)."""
    with open(path) as f:
        names = [line.strip() for line in f if line.strip()]
    if not names:
        raise ValueError(f"{path}: no frame names (expected lines like 'SM1/0000')")
    return names


def write_submission(out_dir: str, frame_names: Sequence[str], predictions: dict[str, tuple[np.ndarray, np.ndarray]],
                     verts_count: int = MANO_VERTS) -> tuple[str, str]:
    """Write OUT/pred.json and OUT/pred.zip (containing pred.json) for the HO-3D challenge.

    frame_names: evaluation.txt order; predictions: name -> (xyz (21,3), verts (V,3)) already in
    submission units (metres, OpenGL, HO-3D joint order; see to_submission_frame).
    Refuses missing frames, wrong shapes and arrays that look like OpenCV (all z > 0).
    """
    missing = [n for n in frame_names if n not in predictions]
    if missing:
        raise ValueError(f"no prediction for {len(missing)} of {len(frame_names)} frames, e.g. {missing[:3]}")
    xyz_list, verts_list = [], []
    for name in frame_names:
        xyz, verts = (np.asarray(a, np.float64) for a in predictions[name])
        if xyz.shape != (21, 3) or verts.shape != (verts_count, 3):
            raise ValueError(f"frame {name}: expected joints (21, 3) and verts ({verts_count}, 3), "
                             f"got {xyz.shape} and {verts.shape}")
        if np.all(xyz[:, 2] > 0) or np.all(verts[:, 2] > 0):
            raise ValueError(f"frame {name}: all z > 0, which looks like OpenCV; HO-3D wants OpenGL (z < 0)")
        xyz_list.append(xyz.tolist())
        verts_list.append(verts.tolist())
    os.makedirs(out_dir, exist_ok=True)
    json_path, zip_path = os.path.join(out_dir, "pred.json"), os.path.join(out_dir, "pred.zip")
    text = json.dumps([xyz_list, verts_list])
    write_text_atomic(json_path, text)
    with atomic_write(zip_path, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("pred.json", text)
    return json_path, zip_path


def load_json_arrays(path: str, what: str) -> list[np.ndarray]:
    """A JSON list of per-frame arrays -> list of float64 arrays, with a clear error."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{what}: {path} not found")
    with open(path) as f:
        data = json.load(f)
    if not isinstance(data, list):
        raise ValueError(f"{what}: {path} is not a JSON list")
    return [np.asarray(x, np.float64) for x in data]


def score_dirs(pred_dir: str, gt_dir: str, out_dir: str, set_name: str = "evaluation") -> dict[str, float]:
    """Score PRED_DIR/pred.json against GT_DIR/{set}_xyz.json, {set}_verts.json; write OUT/scores.txt."""
    pred_path = os.path.join(pred_dir, "pred.json")
    if not os.path.exists(pred_path):
        raise FileNotFoundError(f"prediction file {pred_path} not found")
    with open(pred_path) as f:
        pred = json.load(f)
    if not (isinstance(pred, list) and len(pred) == 2):
        raise ValueError(f"{pred_path}: expected [xyz_list, verts_list]")
    gt_xyz = load_json_arrays(os.path.join(gt_dir, f"{set_name}_xyz.json"), "ground-truth joints")
    gt_verts = load_json_arrays(os.path.join(gt_dir, f"{set_name}_verts.json"), "ground-truth vertices")
    if len(pred[0]) != len(gt_xyz) or len(pred[1]) != len(gt_xyz):
        raise ValueError(f"{pred_path}: {len(pred[0])} joint and {len(pred[1])} vertex entries, "
                         f"ground truth has {len(gt_xyz)} frames")
    try:
        arrays = [np.stack([np.asarray(x, np.float64) for x in a]) for a in (gt_xyz, gt_verts, pred[0], pred[1])]
    except ValueError as e:
        raise ValueError(f"per-frame arrays of unequal shapes in {pred_path} or {gt_dir}: {e}") from None
    scores = ho3d_scores(*arrays)
    os.makedirs(out_dir, exist_ok=True)
    write_text_atomic(os.path.join(out_dir, "scores.txt"), format_scores(scores))
    return scores
