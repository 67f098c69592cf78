"""Raw depth frames for inference: reading, intrinsics, the reference point, voxel grids (numpy).

Depth is returned in millimetres (0 = missing). Formats: 'ho3d' (3-channel PNG, SPEC 7), 'mm16'
(uint16 PNG in mm, DexYCB / RealSense style), 'npy' ((H, W) float array in mm), 'auto' (by file:
.npy -> npy, 8-bit 3-channel PNG -> ho3d, 16-bit PNG -> mm16).
"""
from __future__ import annotations

import functools
import glob
import os
import pickle
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from scipy import ndimage

from sgf_jax.geometry import camera, voxels
from sgf_jax.io import images

FORMATS = ("auto", "ho3d", "mm16", "npy")
IMAGE_EXTS = (".png", ".npy")


class FrameInputError(ValueError):
    """A frame that cannot be used for inference (the message names the file and the reason)."""


def parse_floats(text: str, n: int, flag: str) -> np.ndarray:
    """'a,b,c' -> (n,) float64, with an error naming the flag."""
    try:
        vals = [float(x) for x in str(text).replace(" ", "").split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not np.all(np.isfinite(vals)):
        raise ValueError(f"{flag}: expected {n} comma-separated numbers, got {text!r}")
    return np.asarray(vals, np.float64)


def intrinsics_matrix(text: str | None) -> np.ndarray:
    """'fx,fy,cx,cy' (pixels) -> K (3, 3) float32."""
    if not text:
        raise ValueError("--intrinsics fx,fy,cx,cy (pixels) is required: depth cannot be back-projected "
                         "without it ('ho3d' / 'dexycb': each frame's own, from the dataset's files)")
    fx, fy, cx, cy = parse_floats(text, 4, "--intrinsics fx,fy,cx,cy")
    if fx <= 0 or fy <= 0:
        raise ValueError(f"--intrinsics: focal lengths must be > 0, got fx={fx}, fy={fy}")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)


PER_FRAME_INTRINSICS = ("ho3d", "dexycb")


def intrinsics_source(text: str | None) -> Callable[[str], np.ndarray]:
    """--intrinsics -> a function from a frame's path to its K (3, 3) float32.

    'fx,fy,cx,cy': the same K for every frame. 'ho3d' / 'dexycb': each frame's own, read from the
    dataset's files beside it (FrameInputError naming the file when they are missing or bad):
    HO-3D's ``SEQ/meta/NNNN.pkl`` 'camMat' for ``SEQ/depth/NNNN.png``; DexYCB's
    ``ROOT/calibration/intrinsics/SERIAL_640x480.yml`` (the color camera's: its
    ``aligned_depth_to_color`` frames are registered to it) for
    ``ROOT/SUBJECT/SEQUENCE/SERIAL/aligned_depth_to_color_NNNNNN.png``.
    """
    if text == "ho3d":
        return _ho3d_intrinsics
    if text == "dexycb":
        return lambda path: _dexycb_intrinsics(*_dexycb_root_serial(path))
    K = intrinsics_matrix(text)
    return lambda path: K


def _ho3d_intrinsics(path: str) -> np.ndarray:
    from sgf_jax.io.pickles import load_meta_pickle

    p = Path(path)
    meta_path = p.parent.parent / "meta" / (p.stem + ".pkl")
    if p.parent.name != "depth" or not meta_path.is_file():
        raise FrameInputError(f"{path}: --intrinsics ho3d reads SEQ/meta/{p.stem}.pkl beside "
                              f"SEQ/depth/{p.name}; {meta_path} is not there")
    try:
        meta = load_meta_pickle(meta_path)
    except (pickle.UnpicklingError, EOFError, ValueError, OSError) as e:  # refused or corrupt
        raise FrameInputError(f"{meta_path}: {e}") from None
    K = np.asarray(meta.get("camMat") if isinstance(meta, dict) else None, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FrameInputError(f"{meta_path}: no usable 'camMat' (a 3 x 3 camera matrix with "
                              f"positive focal lengths) for --intrinsics ho3d")
    return K.astype(np.float32)


def _dexycb_root_serial(path: str) -> tuple[str, str]:
    p = Path(path).resolve()
    if len(p.parents) < 4:
        raise FrameInputError(f"{path}: --intrinsics dexycb expects ROOT/SUBJECT/SEQUENCE/SERIAL/"
                              f"{p.name}")
    return str(p.parents[3]), p.parent.name


@functools.lru_cache(maxsize=64)
def _dexycb_intrinsics(root: str, serial: str) -> np.ndarray:
    from sgf_jax.data.dexycb import read_intrinsics

    try:
        return read_intrinsics(root, serial)
    except (OSError, ValueError) as e:  # missing or malformed calibration file
        raise FrameInputError(f"--intrinsics dexycb for camera {serial}: {e}") from None


def expand_inputs(spec: str) -> list[str]:
    """A file, a folder (its .png / .npy files) or a glob -> sorted list of paths."""
    if os.path.isdir(spec):
        paths = [os.path.join(spec, f) for f in sorted(os.listdir(spec)) if f.lower().endswith(IMAGE_EXTS)]
    elif any(ch in spec for ch in "*?["):
        paths = sorted(p for p in glob.glob(spec) if os.path.isfile(p))
    else:
        paths = [spec]
    if not paths:
        raise ValueError(f"--depth {spec!r}: no depth frames found (expected a file, a folder of .png/.npy, or a glob)")
    return paths


def read_depth(path: str, fmt: str = "auto", expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Read one depth frame -> (H, W) float32 mm. Raises FrameInputError naming the file."""
    if fmt not in FORMATS:
        raise ValueError(f"--depth-format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if not os.path.isfile(path):
        raise FrameInputError(f"{path}: file not found")
    if fmt == "auto":
        fmt = "npy" if path.lower().endswith(".npy") else None
    try:
        if fmt == "npy":
            try:
                depth = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise FrameInputError(f"{path}: not a readable .npy array ({e})") from None
            if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
                raise FrameInputError(f"{path}: expected an (H, W) numeric depth array in mm, got {depth.shape} {depth.dtype}")
            depth = depth.astype(np.float32)
            if expected_hw is not None and depth.shape != tuple(expected_hw):
                raise FrameInputError(f"{path}: depth is {depth.shape[1]}x{depth.shape[0]} (WxH), expected "
                                      f"{expected_hw[1]}x{expected_hw[0]}")
        elif fmt == "ho3d":
            depth = images.read_ho3d_depth(path, expected_hw)
        elif fmt == "mm16":
            depth = images.read_uint16_depth(path, expected_hw)
        else:  # auto, PNG: decide by mode
            arr = images.read_png(path, expected_hw)
            if arr.ndim == 3 and arr.dtype == np.uint8:
                depth = images.decode_ho3d_depth(arr)
            elif arr.ndim == 2 and arr.dtype in (np.uint16, np.int32):
                depth = arr.astype(np.float32)
            else:
                raise FrameInputError(f"{path}: cannot tell the depth format of a {arr.dtype} image of shape "
                                      f"{arr.shape}; pass --depth-format ho3d|mm16|npy")
    except images.ImageFormatError as e:
        raise FrameInputError(str(e)) from None
    if not np.any(np.isfinite(depth) & (depth > 0)):
        raise FrameInputError(f"{path}: no valid depth (every pixel is 0, negative or not finite)")
    return depth


def check_intrinsics_fit(K: np.ndarray, hw: tuple[int, int], path: str) -> None:
    """The principal point must lie inside the image, else K belongs to another resolution."""
    h, w = hw
    if not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
        raise FrameInputError(f"{path}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                              f"{w}x{h} image; the intrinsics belong to another resolution")


class Center(NamedTuple):
    """The reference point (mm, camera frame) and how it was obtained."""

    xyz: np.ndarray
    how: str


def estimate_center(depth_mm: np.ndarray, K: np.ndarray, cube_mm: float, near_percentile: float = 1.0,
                    min_blob: int = 50, push_back_mm: float = 0.0, iterations: int = 2) -> Center:
    """Estimate the crop center from depth alone: the nearest depth blob's robust centroid.

    1. z_near = the near_percentile-th percentile of valid depth (robust to a few flying pixels);
    2. the slab z_near .. z_near + cube_mm, split into 8-connected pixel blobs; keep the largest;
    3. center = per-axis median of its back-projected points, z pushed back by push_back_mm
       (default 0: on a synthetic val frame the plain median was 43 mm from the true center and a
       20 mm push made z worse; raise it for scenes seen mostly from the front);
    4. `iterations` times: the same median over all points inside the cube around the center.
    """
    valid = np.isfinite(depth_mm) & (depth_mm > 0)
    if not valid.any():
        raise FrameInputError("no valid depth pixels to estimate the reference point from")
    z_near = float(np.percentile(depth_mm[valid], near_percentile))
    slab = valid & (depth_mm <= z_near + cube_mm)
    labels, n = ndimage.label(slab, structure=np.ones((3, 3), bool))
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    if n == 0 or sizes.max() < min_blob:
        raise FrameInputError(f"no depth blob of at least {min_blob} pixels within {cube_mm:g} mm of the "
                              f"nearest depth {z_near:.0f} mm; pass --center x,y,z")
    blob = labels == (np.argmax(sizes) + 1)
    pts = camera.depth_to_points(np.where(blob, depth_mm, 0.0), K)  # (N, 3) mm
    c = np.median(pts, axis=0) + [0.0, 0.0, push_back_mm]
    all_pts = camera.depth_to_points(depth_mm, K)
    for _ in range(iterations):
        inside = np.all(np.abs(all_pts - c) < cube_mm / 2, axis=1)
        if inside.sum() < min_blob:
            break
        c = np.median(all_pts[inside], axis=0) + [0.0, 0.0, push_back_mm]
    how = (f"estimated from depth: median of the largest 8-connected blob within {cube_mm:g} mm behind "
           f"the nearest depth (percentile {near_percentile:g}: {z_near:.0f} mm), {iterations} refinement(s) "
           f"over the points inside the cube" + (f", z pushed back {push_back_mm:g} mm" if push_back_mm else ""))
    return Center(np.asarray(c, np.float32), how)


class Grids(NamedTuple):
    """Occupancy grids of one frame: vd_pose (G, G, G) uint8, vd_shape (g, g, g) uint8, points."""

    vd_pose: np.ndarray
    vd_shape: np.ndarray
    num_points: int


def voxel_grids(depth_mm: np.ndarray, K: np.ndarray, center: np.ndarray, cube_mm: float,
                pose_grid: int, shape_grid: int, min_points: int = 1) -> Grids:
    """Depth -> points -> cube crop -> binary grids (the transform chain without augmentation)."""
    pts = voxels.crop(camera.depth_to_points(depth_mm, K), center, cube_mm)  # (N, 3) cube frame
    if len(pts) < min_points:
        raise FrameInputError(f"the {cube_mm:g} mm cube around {np.round(center, 1).tolist()} mm holds "
                              f"{len(pts)} depth points (need {min_points}); check --center / --intrinsics")
    return Grids(voxels.voxelize(pts, pose_grid), voxels.voxelize(pts, shape_grid), len(pts))
