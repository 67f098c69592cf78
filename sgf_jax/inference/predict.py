"""Depth frames -> meshes with an exported artifact: hand.ply, object.ply, joints.json, preview.png.

`run(model_dir, depth, intrinsics, out_dir, ...) -> summary` reads and crops every frame on its
own: a frame that fails (unreadable, wrong size, empty crop, ...) is reported with its reason and
the others still run. The frames that crop go through the model `settings.batch_size` at a time
(one artifact call per batch; a last, smaller batch is padded to the next power of two, so a run
compiles at most log2(batch_size) + 1 batch shapes). An artifact that cannot be loaded (another
format version, mismatched manifest) stops everything before the first frame. Each output file is
written whole or not at all (io.files.atomic_write); a full disk stops the run at the frame that
met it (the frames after it would fail the same way): the frames written before it are kept and
the summary lists the ones not attempted.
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
from sgf_jax.io.files import atomic_write, is_disk_full, write_text_atomic

HAND_KEYS = ("hand_verts_refined", "hand_verts")  # first present wins
OBJ_KEYS = ("obj_verts_refined", "obj_verts")


@dataclasses.dataclass(frozen=True)
class InferSettings:
    """depth_format: frames.FORMATS; center: (3,) mm or None (estimate); size: (H, W) or None
    (the first frame's size); min_points: fewer crop points -> the frame fails; preview: write PNGs;
    batch_size: frames per model call (module docstring)."""

    depth_format: str = "auto"
    center: tuple[float, float, float] | None = None
    size: tuple[int, int] | None = None
    min_points: int = 32
    preview: bool = True
    batch_size: int = 4

    def __post_init__(self):
        if self.depth_format not in frames.FORMATS:  # a flag's error, once, not a failure of each frame
            raise ValueError(f"--depth-format: expected one of {', '.join(frames.FORMATS)}, got "
                             f"{self.depth_format!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch size must be a positive integer, got {self.batch_size!r}")


def _pick(out: dict, keys: tuple[str, ...], what: str) -> np.ndarray:
    for k in keys:
        if k in out:
            return out[k][0]
    raise artifact_lib.ArtifactError(f"the artifact outputs {sorted(out)} hold no {what} ({' or '.join(keys)})")


def _frame_dir(out_dir: str, path: str, used: set[str], base: str) -> str:
    """OUT/<the frame's path below ``base`` (the inputs' common folder), without its extension>:
    OUT/0000 for FOLDER/0000.png, OUT/SEQ/depth/0000 for a glob over HO-3D's sequences (whose
    frame numbers repeat in every sequence); a name taken already (0000.npy beside 0000.png)
    gets _2, _3, ..."""
    rel = os.path.relpath(os.path.abspath(path), base)
    stem = os.path.splitext(rel)[0] or "frame"
    name, i = stem, 1
    while name in used:
        i += 1
        name = f"{stem}_{i}"
    used.add(name)
    return os.path.join(out_dir, name)


@dataclasses.dataclass
class _Frame:
    """A frame read and cropped, waiting for its model call."""
    path: str
    depth: np.ndarray
    K: np.ndarray  # (3, 3) its intrinsics
    center: frames.Center
    grids: frames.Grids
    out_dir: str


def _prepare(art: artifact_lib.Artifact, path: str, K: np.ndarray, settings: InferSettings,
             expected_hw: tuple[int, int] | None, out_dir: str) -> _Frame:
    """Read one frame, find its crop center, voxelise its crop (FrameInputError / OSError: why not)."""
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
    return _Frame(path, depth, K, center, grids, out_dir)


def _model_batch(art: artifact_lib.Artifact, batch: list[_Frame]) -> list[dict]:
    """One artifact call for the batch (padded with copies of its last frame to the next power of
    two, see the module docstring) -> each frame's outputs, batch axis kept (1, ...)."""
    n = len(batch)
    size = 1 << (n - 1).bit_length()
    rows = batch + [batch[-1]] * (size - n)
    out = art(np.stack([f.grids.vd_pose for f in rows]), np.stack([f.grids.vd_shape for f in rows]),
              np.stack([f.center.xyz for f in rows]))
    return [{k: v[i:i + 1] for k, v in out.items()} for i in range(n)]


def _write(art: artifact_lib.Artifact, frame: _Frame, out: dict, settings: InferSettings) -> dict:
    """A frame's outputs -> hand.ply, object.ply (not for a hand-only model), joints.json (and
    preview.png); returns the record."""
    path, out_dir = frame.path, frame.out_dir
    hand = _pick(out, HAND_KEYS, "hand vertices")
    obj = _pick(out, OBJ_KEYS, "object vertices") if any(k in out for k in OBJ_KEYS) else None
    os.makedirs(out_dir, exist_ok=True)
    _write_ply(os.path.join(out_dir, "hand.ply"), hand, art.hand_faces)
    if obj is not None:
        _write_ply(os.path.join(out_dir, "object.ply"), obj, art.obj_faces)
    record = {
        "frame": os.path.abspath(path),
        "units": "mm, camera frame (OpenCV: x right, y down, z forward)",
        "center_mm": frame.center.xyz.tolist(), "center_source": frame.center.how,
        "cube_mm": art.cube_mm, "crop_points": frame.grids.num_points,
        "intrinsics_px": [float(frame.K[0, 0]), float(frame.K[1, 1]), float(frame.K[0, 2]),
                          float(frame.K[1, 2])],  # fx, fy, cx, cy
        "joint_order": list(CANONICAL_NAMES),
    }
    for key in ("hand_joints", "hand_joints_posenet", "obj_corners"):  # mesh joints, PoseNet's
        if key in out:
            record[f"{key}_mm"] = out[key][0].tolist()
    write_text_atomic(os.path.join(out_dir, "joints.json"), json.dumps(record, indent=1), fsync=False)
    if settings.preview:
        joints = out.get("hand_joints", out.get("hand_joints_posenet"))
        pictures.frame_preview(os.path.join(out_dir, "preview.png"), frame.depth, frame.K, hand, art.hand_faces, obj,
                               art.obj_faces, None if joints is None else joints[0],
                               title=os.path.basename(path), fsync=False)
    return record


def _write_ply(path: str, verts: np.ndarray, faces: np.ndarray) -> None:
    with atomic_write(path, "wb", fsync=False) as f:  # atomic; a power cut may lose it (files.py)
        trimesh.Trimesh(verts, faces, process=False).export(file_obj=f, file_type="ply")


def run(model_dir: str, depth: str, intrinsics: str, out_dir: str, settings: InferSettings = InferSettings(),
        progress: bool = True) -> dict:
    """All frames of `depth` (file, folder or glob) -> OUT/<frame name>/{hand.ply, object.ply,
    joints.json, preview.png}, the frame name its path below the frames' common folder
    (`_frame_dir`: SEQ/depth/0000 for a glob over sequences). Returns {'ok': [paths], 'failed':
    {path: reason}, 'out_dir', 'center_source'}, and where a full disk stopped the run 'stopped' (the reason) and
    'not_attempted' [paths]; 'summary_not_written' (the reason) when OUT/summary.json could not be
    written."""
    intrinsics_of = frames.intrinsics_source(intrinsics)
    per_frame = intrinsics in frames.PER_FRAME_INTRINSICS
    paths = frames.expand_inputs(depth)
    art = artifact_lib.load(model_dir)
    os.makedirs(out_dir, exist_ok=True)
    expected_hw = settings.size
    done, failed, used, how, stopped = {}, {}, set(), None, None
    base = os.path.commonpath([os.path.dirname(os.path.abspath(p)) for p in paths])

    def fail(path, e):
        msg = str(e)
        failed[path] = msg if path in msg else f"{path}: {msg}"

    def flush(batch):
        nonlocal how, stopped
        if not batch:
            return
        try:
            outs = _model_batch(art, batch)
        except (ValueError, OSError) as e:  # the whole batch's call failed: each frame says why
            for frame in batch:
                fail(frame.path, e)
            return
        for frame, out in zip(batch, outs):
            try:
                record = _write(art, frame, out, settings)
                how = how or record["center_source"]
                done[frame.path] = True
            except (ValueError, OSError) as e:
                fail(frame.path, e)
                if is_disk_full(e):  # so would every frame after it
                    stopped = str(e)
                    return

    batch: list[_Frame] = []
    for path in tqdm(paths, desc="frames", unit="frame", disable=not progress or len(paths) < 2):
        try:
            frame = _prepare(art, path, intrinsics_of(path), settings, expected_hw,
                             _frame_dir(out_dir, path, used, base))
        except (ValueError, OSError) as e:  # FrameInputError and friends: report, go on
            fail(path, e)
            continue
        if expected_hw is None and not per_frame:  # one K: every frame has the first one's size
            expected_hw = frame.depth.shape
        batch.append(frame)
        if len(batch) == settings.batch_size:
            flush(batch)
            batch = []
            if stopped:
                break
    if not stopped:
        flush(batch)
    ok = [p for p in paths if p in done]  # in input order
    summary = {"out_dir": out_dir, "ok": ok, "failed": {p: failed[p] for p in paths if p in failed},
               "center_source": how}
    if stopped:
        summary.update(stopped=stopped, not_attempted=[p for p in paths if p not in done and p not in failed])
    try:
        write_text_atomic(os.path.join(out_dir, "summary.json"), json.dumps(summary, indent=1))
    except OSError as e:
        summary["summary_not_written"] = str(e)
    return summary
