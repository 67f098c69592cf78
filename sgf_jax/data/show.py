"""Draw one frame and its example, to see that the data is right: `python -m sgf_jax.data.show`.

    python -m sgf_jax.data.show --index 0 --out /tmp/frame.png [--split train] [--augment]
        [--config configs/FILE.py[:variant]] [--config.KEY=VALUE ...] [--grid 88] [--seed 0]
    python -m sgf_jax.data.show --source synth --index 0 --out /tmp/frame.png [--arg width=320 ...]
    python -m sgf_jax.data.show --source shards --arg path=/tmp/shards/val --split val --index 0 \\
        --out /tmp/record.png     # a prepared shard's crop record

The first form draws a frame of a training config's data (default: the default run's,
configs/synth.py:tiny), at its PoseNet grid and cube; the others name a source (grid 88, cube 200
mm unless given). Panels: the depth image with the projected joints, corners and mesh vertices
and the crop window (for a shard's crop record, which keeps no depth image: its points in the cube
frame); V_D max projections along z, y and x with the hand / object surface-voxel targets
outlined, the ground-truth joints and the heatmap peaks (from the separable factors); the meshes
in 3-D.
"""
from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sgf_jax import config as config_lib  # noqa: E402
from sgf_jax.data import cli  # noqa: E402
from sgf_jax.data.transforms import QUANT, Transform, TransformConfig  # noqa: E402
from sgf_jax.geometry import camera, voxels  # noqa: E402
from sgf_jax.io.files import savefig_atomic, unwritable_folder  # noqa: E402

BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11),
         (11, 12), (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20)]


def heatmap_peaks(factors, g):
    """(K, 3, g) separable factors -> (K, 3) peak cell centres in g-grid units (argmax per axis)."""
    return np.argmax(factors, axis=-1).astype(np.float32) + 0.5


def _skeleton(ax, pts, color, lw=1.0):
    if len(pts) == 21:
        for a, b in BONES:
            ax.plot([pts[a, 0], pts[b, 0]], [pts[a, 1], pts[b, 1]], color=color, lw=lw)


def _crop_panel(fig, ax, crop: dict, example: dict):
    """A shard's crop record (no depth image kept): its points in the cube frame, x-y, by z."""
    p = crop["points_q"].astype(np.float32) / QUANT
    sc = ax.scatter(p[:, 0], p[:, 1], s=0.5, c=p[:, 2], cmap="viridis")
    fig.colorbar(sc, ax=ax, fraction=0.03, label="z (cube units)")
    for key, color in (("hand_verts", "orange"), ("obj_verts", "cyan")):
        ax.scatter(crop[key][:, 0], crop[key][:, 1], s=0.3, c=color, alpha=0.3)
    _skeleton(ax, crop["joints"], "red")
    ax.scatter(crop["joints"][:, 0], crop["joints"][:, 1], s=8, c="red", label="joints")
    ax.scatter(crop["corners"][:, 0], crop["corners"][:, 1], s=12, c="white", marker="s",
               edgecolors="k", label="corners")
    ax.set_xlim(-1, 1), ax.set_ylim(1, -1), ax.set_aspect("equal")
    ax.set_title(f"crop record: {len(p)} points (cube frame x-y), frame "
                 f"{int(example['frame_id'])}, obj {int(example['obj_id'])}")
    ax.legend(loc="lower right", fontsize=7)


def draw(frame: dict, example: dict, cfg: TransformConfig, hand_faces, obj_faces, title: str = ""):
    """-> a matplotlib Figure with the six panels; ``frame`` a source's frame, or a shard's crop
    record (the first panel then shows its points instead of a depth image)."""
    G, g = cfg.pose_grid, cfg.g
    vd = voxels.unpack_bits(example["vd_pose"], G)
    vh = voxels.unpack_bits(example["vox_hand"], g)
    vo = voxels.unpack_bits(example["vox_obj"], g)
    fig = plt.figure(figsize=(18, 10))

    ax = fig.add_subplot(2, 3, 1)
    if "depth" in frame:
        _depth_panel(fig, ax, frame, example)
    else:
        _crop_panel(fig, ax, frame, example)
    _voxel_panels(fig, example, vd, vh, vo, G, g)
    _mesh_panel(fig, example, vd, G, hand_faces, obj_faces)
    _text_panel(fig, example, cfg, vd, vh, vo, G, g, title)
    fig.tight_layout()
    return fig


def _depth_panel(fig, ax, frame: dict, example: dict):
    depth = np.where(np.isfinite(frame["depth"]) & (frame["depth"] > 0), frame["depth"], np.nan)
    im = ax.imshow(depth, cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.03, label="depth mm")
    K = frame["K"]
    for key, color, s in (("hand_verts", "orange", 0.3), ("obj_verts", "cyan", 0.3)):
        uv = camera.project(np.asarray(frame[key], np.float32), K)
        ax.scatter(uv[:, 0], uv[:, 1], s=s, c=color, alpha=0.3)
    uvj = camera.project(np.asarray(frame["joints"], np.float32), K)
    _skeleton(ax, uvj, "red")
    ax.scatter(uvj[:, 0], uvj[:, 1], s=8, c="red", label="joints")
    uvc = camera.project(np.asarray(frame["obj_corners"], np.float32), K)
    ax.scatter(uvc[:, 0], uvc[:, 1], s=12, c="white", marker="s", edgecolors="k", label="corners")
    c, half = example["center"], float(example["cube"]) / 2
    box = camera.project(np.array([[c[0] - half, c[1] - half, c[2] - half],
                                   [c[0] + half, c[1] + half, c[2] - half]], np.float32), K)
    ax.add_patch(plt.Rectangle(box[0], *(box[1] - box[0]), fill=False, ec="k", ls="--", label="cube (near face)"))
    ax.set_title(f"depth {depth.shape[1]}x{depth.shape[0]}, frame {int(example['frame_id'])}, "
                 f"obj {int(example['obj_id'])}")
    ax.legend(loc="lower right", fontsize=7)


def _voxel_panels(fig, example, vd, vh, vo, G, g):
    joints_g = voxels.to_grid(example["joints"], G)
    corners_g = voxels.to_grid(example["corners"], G)
    peaks_h = heatmap_peaks(example["hm_hand_factors"], g) * (G / g)
    peaks_o = heatmap_peaks(example["hm_obj_factors"], g) * (G / g)
    for i, (axis, (a, b), name) in enumerate([(2, (0, 1), "x-y (max over z)"), (1, (0, 2), "x-z (max over y)"),
                                             (0, (1, 2), "y-z (max over x)")]):
        ax = fig.add_subplot(2, 3, 2 + i)
        ax.imshow(vd.max(axis=axis).T, cmap="gray_r", origin="upper", extent=(0, G, G, 0), vmax=2)
        for vox, color in ((vh, "orange"), (vo, "deepskyblue")):
            proj = np.kron(vox.max(axis=axis).T, np.ones((G // g, G // g))) if G % g == 0 else vox.max(axis=axis).T
            ax.contour(np.arange(proj.shape[1]) + 0.5, np.arange(proj.shape[0]) + 0.5, proj, levels=[0.5],
                       colors=color, linewidths=0.8)
        _skeleton(ax, joints_g[:, [a, b]], "red", 0.8)
        ax.scatter(joints_g[:, a], joints_g[:, b], s=10, c="red", label="GT joints")
        ax.scatter(peaks_h[:, a], peaks_h[:, b], s=25, facecolors="none", edgecolors="lime", label="heatmap peaks")
        ax.scatter(corners_g[:, a], corners_g[:, b], s=12, c="blue", marker="s", label="GT corners")
        ax.scatter(peaks_o[:, a], peaks_o[:, b], s=25, facecolors="none", edgecolors="magenta", marker="s",
                   label="corner peaks")
        ax.set_xlim(0, G)
        ax.set_ylim(G, 0)
        ax.set_title(f"V_D {G}^3 {name}; targets {g}^3: hand orange, object blue")
        if i == 0:
            ax.legend(loc="lower right", fontsize=7)


def _mesh_panel(fig, example, vd, G, hand_faces, obj_faces):
    ax = fig.add_subplot(2, 3, 5, projection="3d")
    hv, ov = example["hand_verts"], example["obj_verts"]
    ax.plot_trisurf(ov[:, 0], ov[:, 1], ov[:, 2], triangles=obj_faces, color="deepskyblue", alpha=0.4, lw=0)
    if bool(example["has_hand"]):
        ax.plot_trisurf(hv[:, 0], hv[:, 1], hv[:, 2], triangles=hand_faces, color="orange", alpha=0.6, lw=0)
    j = example["joints"]
    for a_, b_ in BONES if len(j) == 21 else []:
        ax.plot(*j[[a_, b_]].T, color="red", lw=1)
    pts = vd.nonzero()
    sub = np.random.default_rng(0).permutation(len(pts[0]))[:3000]
    p = voxels.from_grid(np.stack(pts, -1)[sub] + 0.5, G)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.5, c="k", alpha=0.3)
    ax.set_xlim(-1, 1), ax.set_ylim(-1, 1), ax.set_zlim(-1, 1)
    ax.view_init(elev=-70, azim=-90)  # looking roughly along +z (camera view), y down
    ax.set_title("GT meshes + V_D points (cube frame)")


def peak_agreement(example: dict, g: int) -> tuple[float | None, int, int]:
    """(the largest distance, in cells of the g grid, between a joint inside the cube and its
    heatmap's peak, None if none is inside; the joints inside; outside). A joint outside the cube
    is left out: its heatmap can only peak at the cube's edge."""
    inside = np.all(np.abs(example["joints"]) < 1.0, axis=1)
    off = np.abs(voxels.to_grid(example["joints"], g) - heatmap_peaks(example["hm_hand_factors"], g))[inside]
    return (float(off.max()) if len(off) else None), int(inside.sum()), int((~inside).sum())


def _text_panel(fig, example, cfg, vd, vh, vo, G, g, title):
    ax = fig.add_subplot(2, 3, 6)
    ax.axis("off")
    worst, n_in, n_out = peak_agreement(example, g)
    jm = "-" if worst is None else f"{worst:.2f}"
    outside = f"; {n_out} outside the cube" if n_out else ""
    lines = [title, f"pose grid {G}, shape grid {g}, cube {float(example['cube']):g} mm, augment {cfg.augment}",
             f"center {np.round(example['center'], 1).tolist()} mm",
             f"V_D occupied: {int(vd.sum())} of {G ** 3} voxels",
             f"hand surface voxels {int(vh.sum())}, object {int(vo.sum())}",
             f"max |joint - heatmap peak| = {jm} cells of {g} (<= 0.5 expected)",
             f"  over the {n_in} joints inside the cube{outside}",
             f"NaN depth pixels treated as missing: {int(example.get('_nan_pixels', 0))}"]
    ax.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=10)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgf_jax.data.show",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_source_arguments(p, "a frame of this training config's data")
    p.add_argument("--split", default="train")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--grid", type=config_lib.count(2), default=None,
                   help="PoseNet grid G, shape grid G / 2 (default: the config's, or 88 with --source)")
    p.add_argument("--augment", action="store_true", help="apply the training augmentation (rng from --seed)")
    p.add_argument("--seed", type=int, default=0)
    args = cli.parse(p, sys.argv[1:] if argv is None else argv)
    why = unwritable_folder(os.path.dirname(os.path.abspath(args.out)))
    if why:  # before the frame is read and drawn
        raise SystemExit(f"error: --out {args.out}: {why}")
    chosen = cli.open_source(args, args.split)
    src = chosen.source
    if not 0 <= args.index < len(src):
        raise SystemExit(f"error: --index {args.index}: expected 0..{len(src) - 1}")
    cube_mm = chosen.cube_mm
    if src.kind == "crop" and cube_mm != src.cube_mm:  # fixed when the shards were prepared
        if args.cube_mm is not None or chosen.config is not None:
            print(f"cube {cube_mm:g} mm: the shards were cropped at {src.cube_mm:g} mm; using that")
        cube_mm = src.cube_mm
    grid = args.grid or (chosen.config.data.pose_grid if chosen.config is not None else 88)
    try:
        cfg = TransformConfig(pose_grid=grid, cube_mm=cube_mm, augment=args.augment)
    except ValueError as err:
        raise SystemExit(f"error: {err} (pose_grid: --grid or the config's data.pose_grid)") from None
    frame = src[args.index]
    if "_skipped" in frame:
        raise SystemExit(f"frame {args.index} was skipped by the source: {frame.get('_reason')}")
    example = Transform(cfg, src.hand_faces, src.obj_faces, src.kind)(
        frame, np.random.default_rng(args.seed))
    fig = draw(frame, example, cfg, src.hand_faces, src.obj_faces,
               title=f"{chosen.name}/{args.split}[{args.index}]")
    try:
        savefig_atomic(fig, args.out, dpi=80)
    except OSError as err:  # a full disk, a missing or read-only folder: named, no partial file
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
