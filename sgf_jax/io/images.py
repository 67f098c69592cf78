"""Depth PNG readers and writers (pillow), returning depth in millimetres (0 = missing).

- HO-3D: 3-channel 8-bit PNG, depth_m = (R + 256 G) * HO3D_DEPTH_SCALE (the official constant).
  The channels are cast to int32 *before* the multiply (uint8 * 256 wraps under NumPy 2).
- DexYCB: single-channel uint16 PNG in millimetres (aligned_depth_to_color_%06d.png).

Every reader raises `ImageFormatError` naming the path for a missing, corrupt, truncated,
wrong-mode or wrong-size file.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
from PIL import Image

from sgf_jax.io.files import DataFileError

HO3D_DEPTH_SCALE = 0.00012498664727900177  # metres per unit of (R + 256 G), HO-3D official
HO3D_DEPTH_STEP_MM = HO3D_DEPTH_SCALE * 1000.0  # quantisation step, about 0.125 mm
HO3D_MAX_DEPTH_MM = 65535 * HO3D_DEPTH_STEP_MM


class ImageFormatError(DataFileError):
    """An image file is missing, unreadable, or not the expected format / size."""


def read_png(path: str | os.PathLike, expected_hw: Sequence[int] | None = None) -> np.ndarray:
    """Decode an image file fully -> numpy array (H, W) or (H, W, C); errors name the path."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ImageFormatError(f"{path}: image file not found")
    try:
        with Image.open(path) as im:
            im.load()  # forces the full decode, so truncation is caught here
            arr = np.array(im)
    except (OSError, SyntaxError, ValueError) as e:
        raise ImageFormatError(f"{path}: corrupt or truncated image ({e})") from e
    if expected_hw is not None and tuple(arr.shape[:2]) != tuple(expected_hw):
        raise ImageFormatError(
            f"{path}: image is {arr.shape[1]}x{arr.shape[0]} (WxH), expected "
            f"{expected_hw[1]}x{expected_hw[0]}")
    return arr


def decode_ho3d_depth(rgb: np.ndarray) -> np.ndarray:
    """(H, W, >=2) uint8 [R, G, ...] -> (H, W) float32 mm."""
    r = rgb[..., 0].astype(np.int32)
    g = rgb[..., 1].astype(np.int32)
    return ((r + 256 * g) * (HO3D_DEPTH_SCALE * 1000.0)).astype(np.float32)


def encode_ho3d_depth(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) mm -> (H, W, 3) uint8 in the HO-3D encoding (B = 0); 0 / non-finite -> 0."""
    d = np.asarray(depth_mm, np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    if d.max(initial=0.0) > HO3D_MAX_DEPTH_MM:
        raise ValueError(f"depth {d.max():.1f} mm exceeds the HO-3D encoding's {HO3D_MAX_DEPTH_MM:.1f} mm")
    v = np.rint(d / HO3D_DEPTH_STEP_MM).astype(np.int64)  # (H, W) quantised units
    out = np.zeros(d.shape + (3,), np.uint8)
    out[..., 0] = v % 256
    out[..., 1] = v // 256
    return out


def read_ho3d_depth(path: str | os.PathLike, expected_hw: Sequence[int] | None = None) -> np.ndarray:
    """HO-3D depth PNG -> (H, W) float32 mm (0 = missing)."""
    arr = read_png(path, expected_hw)
    if arr.ndim != 3 or arr.shape[2] < 3 or arr.dtype != np.uint8:
        raise ImageFormatError(
            f"{os.fspath(path)}: HO-3D depth must be an 8-bit 3-channel PNG, got shape {arr.shape} "
            f"dtype {arr.dtype}")
    return decode_ho3d_depth(arr)


def write_ho3d_depth(path: str | os.PathLike, depth_mm: np.ndarray) -> None:
    """Write (H, W) depth in mm as an HO-3D 3-channel PNG."""
    Image.fromarray(encode_ho3d_depth(depth_mm), mode="RGB").save(os.fspath(path))


def read_uint16_depth(path: str | os.PathLike, expected_hw: Sequence[int] | None = None,
                      mm_per_unit: float = 1.0) -> np.ndarray:
    """uint16 depth PNG (DexYCB: millimetres) -> (H, W) float32 mm (0 = missing)."""
    arr = read_png(path, expected_hw)
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint8):
        raise ImageFormatError(
            f"{os.fspath(path)}: expected a single-channel 16-bit depth PNG, got shape {arr.shape} "
            f"dtype {arr.dtype}")
    return (arr.astype(np.float32) * np.float32(mm_per_unit))


def write_uint16_depth(path: str | os.PathLike, depth_mm: np.ndarray, mm_per_unit: float = 1.0) -> None:
    """Write (H, W) depth in mm as a uint16 PNG (rounded to `mm_per_unit`)."""
    d = np.asarray(depth_mm, np.float64)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    v = np.rint(d / mm_per_unit)
    if v.max(initial=0) > 65535:
        raise ValueError(f"depth {d.max():.1f} mm does not fit a uint16 PNG at {mm_per_unit} mm/unit")
    Image.fromarray(v.astype(np.uint16)).save(os.fspath(path))
