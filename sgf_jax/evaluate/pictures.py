"""Pictures: an inference preview (depth + projected meshes + 3D view) and an evaluation grid.

matplotlib with the Agg backend (no display needed); every function writes one PNG.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from sgf_jax.geometry import camera  # noqa: E402
from sgf_jax.io.files import savefig_atomic  # noqa: E402

HAND_COLOR, OBJ_COLOR, GT_COLOR = "tab:red", "tab:blue", "tab:green"
# Canonical order (SPEC 9): wrist, then 4 joints per finger thumb..little.
BONES = [(0, 1 + 4 * f) for f in range(5)] + [(1 + 4 * f + i, 2 + 4 * f + i) for f in range(5) for i in range(3)]


def _mesh_3d(ax, verts, faces, color, alpha=0.5):
    ax.add_collection3d(Poly3DCollection(verts[faces], facecolor=color, edgecolor="none", alpha=alpha))


def _equal_3d(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 1e-6
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


def frame_preview(path: str, depth_mm: np.ndarray, K: np.ndarray, hand_verts: np.ndarray, hand_faces: np.ndarray,
                  obj_verts: np.ndarray | None, obj_faces: np.ndarray | None,
                  joints: np.ndarray | None = None, title: str = "", tight_layout: bool = False,
                  fsync: bool = True) -> None:
    """Left: the depth image with projected hand (red) / object (blue) vertices and the joints;
    right: a 3D view of both meshes (camera frame, mm; y and z flipped so up is up). obj_verts
    None: the hand alone (a hand-only model). The panels sit at fixed positions;
    tight_layout=True fits them with matplotlib's tight layout instead, which draws the figure
    once more to measure it (1.47-1.48x slower: benchmarks/inference.py --preview; infer writes
    one picture per frame). Written whole or not at all; ``fsync``: io.files.atomic_write's."""
    fig = plt.figure(figsize=(11, 5))
    ax = fig.add_subplot(1, 2, 1)
    valid = depth_mm[np.isfinite(depth_mm) & (depth_mm > 0)]
    lo, hi = (np.percentile(valid, [1, 99]) if valid.size else (0, 1))
    ax.imshow(np.where(depth_mm > 0, depth_mm, np.nan), cmap="gray_r", vmin=lo, vmax=hi)
    for v, color in ((obj_verts, OBJ_COLOR), (hand_verts, HAND_COLOR)):
        if v is None:
            continue
        uv = camera.project(np.asarray(v, np.float64), np.asarray(K, np.float64))
        ax.scatter(uv[:, 0], uv[:, 1], s=0.5, c=color, alpha=0.6)
    if joints is not None:
        uv = camera.project(np.asarray(joints, np.float64), np.asarray(K, np.float64))
        for a, b in BONES if len(uv) == 21 else ():
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], c="yellow", lw=1)
        ax.scatter(uv[:, 0], uv[:, 1], s=6, c="yellow")
    ax.set_title("depth + projected meshes" + (f"\n{title}" if title else ""), fontsize=9)
    ax.axis("off")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    flip = np.array([1.0, -1.0, -1.0])  # OpenCV -> a y-up view
    h = np.asarray(hand_verts) * flip
    o = np.zeros((0, 3)) if obj_verts is None else np.asarray(obj_verts) * flip
    if obj_verts is not None:
        _mesh_3d(ax3, o, obj_faces, OBJ_COLOR, 0.35)
    _mesh_3d(ax3, h, hand_faces, HAND_COLOR, 0.6)
    _equal_3d(ax3, np.concatenate([h, o]))
    ax3.view_init(elev=15, azim=-70)
    ax3.set_title("3D view (mm)", fontsize=9)
    if tight_layout:
        fig.tight_layout()
    else:
        fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.9, wspace=0.02)
    savefig_atomic(fig, path, fsync, dpi=90)


def prediction_grid(path: str, samples: list[dict], max_rows: int = 6) -> None:
    """Predictions vs ground truth, one row per sample, cube frame.

    samples: dicts with 'vd' (G, G, G) occupancy, 'hand_pred', 'hand_gt' (Vh, 3), 'obj_pred',
    'obj_gt' (Vo, 3) (or joints and corners), optional 'title'. Columns: hand over the input's
    front view (x-y), object over it, and a side view (z-y) of both; prediction red / blue,
    ground truth green.
    """
    rows = samples[:max_rows]
    if not rows:
        raise ValueError("prediction_grid: no samples")
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 3 * len(rows)), squeeze=False)
    for r, s in enumerate(rows):
        vd = np.asarray(s["vd"])
        front = vd.max(axis=2).T  # (y, x) image of the [x, y, z] grid
        side = vd.max(axis=0)     # (y, z)
        panels = ((front, (0, 1), [("hand_gt", GT_COLOR), ("hand_pred", HAND_COLOR)], "hand, front"),
                  (front, (0, 1), [("obj_gt", GT_COLOR), ("obj_pred", OBJ_COLOR)], "object, front"),
                  (side, (2, 1), [("hand_gt", GT_COLOR), ("obj_gt", GT_COLOR), ("hand_pred", HAND_COLOR),
                                  ("obj_pred", OBJ_COLOR)], "side"))
        for c, (img, (i, j), sets, name) in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img, cmap="gray_r", extent=(-1, 1, 1, -1), alpha=0.4)
            for key, color in sets:
                p = np.asarray(s[key])
                big = len(p) <= 100  # joints or corners (a PoseNet-only model), not a mesh
                ax.scatter(p[:, i], p[:, j], s=8.0 if big else 0.4, c=color, alpha=0.8 if big else 0.5)
            ax.set_xlim(-1, 1)
            ax.set_ylim(1, -1)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{s.get('title', '')} {name}".strip(), fontsize=8)
    fig.suptitle("prediction (red / blue) vs ground truth (green), cube frame", fontsize=9)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=80)
