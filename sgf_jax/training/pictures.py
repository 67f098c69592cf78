"""A PNG comparing one validation prediction with its ground truth (two orthogonal views)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgf_jax.io.files import savefig_atomic


def prediction_figure(pred: dict, gt: dict, vd: np.ndarray, hand_faces, obj_faces,
                      path: Path) -> Path:
    """pred / gt: cube-frame arrays ('hand_verts' (Vh,3), 'obj_verts' (Vo,3), joints (21,3) as
    'hand_joints' / 'hand_joints_posenet' vs gt 'joints', 'obj_corners' vs 'corners'); vd: (g,g,g)
    input occupancy. Left: front view (x, y), right: top view (x, z); ground truth grey."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    occ = np.argwhere(vd > 0.5)
    g = vd.shape[0]
    pts = (occ + 0.5) / g * 2 - 1 if len(occ) else np.zeros((0, 3))
    views = [("front (x, y)", 0, 1), ("top (x, z)", 0, 2)]
    for ax, (title, i, j) in zip(axes[:2], views):
        ax.scatter(pts[:, i], pts[:, j], s=2, c="0.85", label="input V_D")
        if "hand_verts" in gt and "hand_verts" in pred:
            ax.scatter(gt["hand_verts"][:, i], gt["hand_verts"][:, j], s=1, c="0.4", label="GT hand")
            ax.scatter(pred["hand_verts"][:, i], pred["hand_verts"][:, j], s=1, c="tab:red",
                       label="pred hand")
        if "obj_verts" in pred:
            ax.scatter(gt["obj_verts"][:, i], gt["obj_verts"][:, j], s=1, c="tab:green",
                       label="GT object")
            ax.scatter(pred["obj_verts"][:, i], pred["obj_verts"][:, j], s=1, c="tab:blue",
                       label="pred object")
        ax.set_title(title)
        ax.set_xlim(-1, 1)
        ax.set_ylim(1, -1) if j == 1 else ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
    ax = axes[2]
    ax.scatter(gt["joints"][:, 0], gt["joints"][:, 1], c="k", s=25, label="GT joints")
    for key, color, label in (("hand_joints_posenet", "tab:red", "PoseNet joints"),
                              ("hand_joints", "tab:orange", "mesh joints")):
        if key in pred:
            j = pred[key]
            ax.scatter(j[:, 0], j[:, 1], c=color, s=25, marker="x", label=label)
            for a, b in zip(gt["joints"], j):
                ax.plot([a[0], b[0]], [a[1], b[1]], c=color, lw=0.5)
    if "obj_corners" in pred:
        ax.scatter(gt["corners"][:, 0], gt["corners"][:, 1], c="0.5", s=25, label="GT corners")
        ax.scatter(pred["obj_corners"][:, 0], pred["obj_corners"][:, 1], c="tab:blue", s=25,
                   marker="x", label="pred corners")
    ax.set_title("keypoints, front view")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    for a, scale in zip(axes, (4, 4, 1)):
        a.legend(loc="lower right", fontsize=7, markerscale=scale)
    fig.suptitle("validation frame: prediction vs ground truth (cube frame)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    savefig_atomic(fig, path, dpi=90)
    return path
