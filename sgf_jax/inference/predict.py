"""Depth frames -> meshes with an exported artifact: hand.ply, object.ply, joints.json, preview.png.

`run(model_dir, depth, intrinsics, out_dir, ...) -> summary` processes every frame on its own: a
frame that fails (unreadable, wrong size, empty crop, ...) is reported with its reason and the
others still run. An artifact that cannot be loaded (another format version, mismatched
manifest) stops everything before the first frame.
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import trimesh
from tqdm import tqdm

from sgf_jax.evaluate import pictures
from sgf_jax.hands.joints import CANONICAL_NAMES
from sgf_jax.inference import artifact as artifact_lib
from sgf_jax.inference import frames

HAND_KEYS = ("hand_verts_refined", "hand_verts")  # first present wins
OBJ_KEYS = ("obj_verts_refined", "obj_verts")


@dataclasses.dataclass(frozen=True)
class InferSettings:
    """depth_format: frames.FORMATS; center: (3,) mm or None (estimate); size: (H, W) or None
    (the first frame's size); min_points: fewer crop points -> the frame fails; preview: write PNGs."""

    depth_format: str = "auto"
    center: tuple[float, float, float] | None = None
    size: tuple[int, int] | None = None
    min_points: int = 32
    preview: bool = True


def _pick(out: dict, keys: tuple[str, ...], what: str) -> np.ndarray:
    for k in keys:
        if k in out:
            return out[k][0]
    raise artifact_lib.ArtifactError(f"the artifact outputs {sorted(out)} hold no {what} ({' or '.join(keys)})")


def _frame_dir(out_dir: str, path: str, used: set[str]) -> str:
    stem = os.path.splitext(os.path.basename(path))[0] or "frame"
    name, i = stem, 1
    while name in used:
        i += 1
        name = f"{stem}_{i}"
    used.add(name)
    return os.path.join(out_dir, name)


def predict_frame(art: artifact_lib.Artifact, path: str, K: np.ndarray, settings: InferSettings,
                  expected_hw: tuple[int, int] | None, out_dir: str) -> tuple[dict, tuple[int, int]]:
    """One frame -> files in out_dir; returns (its joints.json record, the depth's (H, W))."""
    depth = frames.read_depth(path, settings.depth_format, expected_hw)
    frames.check_intrinsics_fit(K, depth.shape, path)
    if settings.center is not None:
        center = frames.Center(np.asarray(settings.center, np.float32), "given (--center)")
    else:
        try:
            center = frames.estimate_center(depth, K, art.cube_mm)
        except frames.FrameInputError as e:
            raise frames.FrameInputError(f"{path}: {e}") from None
    try:
        grids = frames.voxel_grids(depth, K, center.xyz, art.cube_mm, art.pose_grid, art.shape_grid,
                                   settings.min_points)
    except frames.FrameInputError as e:
        raise frames.FrameInputError(f"{path}: {e}") from None
    out = art(grids.vd_pose[None], grids.vd_shape[None], center.xyz[None])
    hand, obj = _pick(out, HAND_KEYS, "hand vertices"), _pick(out, OBJ_KEYS, "object vertices")
    os.makedirs(out_dir, exist_ok=True)
    trimesh.Trimesh(hand, art.hand_faces, process=False).export(os.path.join(out_dir, "hand.ply"))
    trimesh.Trimesh(obj, art.obj_faces, process=False).export(os.path.join(out_dir, "object.ply"))
    record = {
        "frame": os.path.abspath(path),
        "units": "mm, camera frame (OpenCV: x right, y down, z forward)",
        "center_mm": center.xyz.tolist(), "center_source": center.how,
        "cube_mm": art.cube_mm, "crop_points": grids.num_points,
        "joint_order": list(CANONICAL_NAMES),
    }
    for key in ("hand_joints", "pose_joints", "obj_corners"):
        if key in out:
            record[f"{key}_mm"] = out[key][0].tolist()
    with open(os.path.join(out_dir, "joints.json"), "w") as f:
        json.dump(record, f, indent=1)
    if settings.preview:
        joints = out.get("hand_joints", out.get("pose_joints"))
        pictures.frame_preview(os.path.join(out_dir, "preview.png"), depth, K, hand, art.hand_faces, obj,
                               art.obj_faces, None if joints is None else joints[0],
                               title=os.path.basename(path))
    return record, depth.shape


def run(model_dir: str, depth: str, intrinsics: str, out_dir: str, settings: InferSettings = InferSettings(),
        progress: bool = True) -> dict:
    """All frames of `depth` (file, folder or glob) -> OUT/<frame name>/{hand.ply, object.ply,
    joints.json, preview.png}. Returns {'ok': [paths], 'failed': {path: reason}, 'out_dir'}."""
    K = frames.intrinsics_matrix(intrinsics)
    paths = frames.expand_inputs(depth)
    art = artifact_lib.load(model_dir)
    os.makedirs(out_dir, exist_ok=True)
    expected_hw = settings.size
    ok, failed, used, how = [], {}, set(), None
    for path in tqdm(paths, desc="frames", unit="frame", disable=not progress or len(paths) < 2):
        try:
            record, hw = predict_frame(art, path, K, settings, expected_hw, _frame_dir(out_dir, path, used))
            how = how or record["center_source"]
            ok.append(path)
            if expected_hw is None:  # one set of intrinsics: every frame must have the first one's size
                expected_hw = hw
        except (ValueError, OSError) as e:  # FrameInputError and friends: report, go on
            msg = str(e)
            failed[path] = msg if path in msg else f"{path}: {msg}"
    summary = {"out_dir": out_dir, "ok": ok, "failed": failed, "center_source": how}
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary
