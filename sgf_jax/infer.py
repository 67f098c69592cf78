"""Meshes from depth frames with an exported model (python -m sgf_jax.infer).

    python -m sgf_jax.infer --model ARTIFACT_DIR --depth FRAME|DIR|'GLOB' \
        --intrinsics fx,fy,cx,cy|ho3d|dexycb [--depth-format auto|ho3d|mm16|npy] [--center x,y,z] \
        --out OUTDIR

Writes OUTDIR/<frame>/hand.ply, object.ply, joints.json (mm, OpenCV camera frame) and preview.png,
plus OUTDIR/summary.json; <frame> is the frame's path below the frames' common folder without
its extension (0000 for DIR/0000.png; SM1/depth/0000 for 'HO3D_v3/evaluation/*/depth/*.png').
Without --center the crop center is estimated from the depth (the method is written to
joints.json). Exit status: 0 all frames ok, 1 some failed (or a full disk
stopped the run: the frames written are kept, the others are listed), 2 nothing ran.
The compiled model is kept in XLA's persistent cache (--compilation-cache, by default training's
$SGF_JAX_CACHE/xla, ~/.cache/sgf_jax/xla when that is unset), so a later run on the same machine
starts without its compile.
"""
from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgf_jax.infer", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="artifact directory written by python -m sgf_jax.export")
    p.add_argument("--depth", required=True, help="a depth frame, a folder of frames, or a quoted glob")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels for every frame, or 'ho3d' / 'dexycb': "
                                        "each frame's own from the dataset's files beside it "
                                        "(HO-3D SEQ/meta/NNNN.pkl camMat; DexYCB "
                                        "ROOT/calibration/intrinsics/SERIAL_640x480.yml)")
    p.add_argument("--depth-format", default="auto", help="auto (default), ho3d, mm16 or npy (mm)")
    p.add_argument("--center", help="x,y,z crop center in mm, camera frame (default: estimated from depth)")
    p.add_argument("--size", help="WxH every frame must have (default: the first frame's size)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-preview", action="store_true", help="skip preview.png")
    p.add_argument("--batch-size", type=int, default=4,  # = predict.InferSettings.batch_size
                   help="frames per model call (default %(default)s; more is faster on a GPU and, "
                        "for small models, on a CPU)")
    p.add_argument("--compilation-cache", default="default",
                   help="XLA's persistent compilation cache: a later run skips the model's compile "
                        "(default: $SGF_JAX_CACHE/xla, ~/.cache/sgf_jax/xla when that is unset, as "
                        "training's; '' = off)")
    a = p.parse_args(argv)

    from sgf_jax import runtime
    from sgf_jax.inference import artifact, frames, predict  # after parsing: --help stays fast
    from sgf_jax.io.files import unwritable_folder

    runtime.enable_compilation_cache(a.compilation_cache)
    why = unwritable_folder(a.out)
    if why:  # before the model is loaded and compiled
        print(f"error: --out {a.out}: {why}", file=sys.stderr)
        return 2

    try:
        center = tuple(frames.parse_floats(a.center, 3, "--center x,y,z")) if a.center else None
        size = None
        if a.size:
            w, _, h = a.size.lower().partition("x")
            if not (w.isdigit() and h.isdigit()):
                raise ValueError(f"--size: expected WxH such as 640x480, got {a.size!r}")
            size = (int(h), int(w))
        if a.batch_size < 1:
            raise ValueError(f"--batch-size must be a positive integer, got {a.batch_size}")
        settings = predict.InferSettings(depth_format=a.depth_format, center=center, size=size,
                                         preview=not a.no_preview, batch_size=a.batch_size)
        summary = predict.run(a.model, a.depth, a.intrinsics, a.out, settings)
    except (artifact.ArtifactError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path, reason in summary["failed"].items():
        print(f"failed: {reason}", file=sys.stderr)
    if summary["ok"] and center is None:
        print(f"crop center: {summary['center_source']}")
    print(f"{len(summary['ok'])} frame(s) written to {a.out}, {len(summary['failed'])} failed")
    if "stopped" in summary:
        print(f"error: stopped, the disk is full ({summary['stopped']}); "
              f"{len(summary['not_attempted'])} frame(s) not attempted. The frames written are "
              f"kept: free space in {a.out} (or pick another --out) and run again", file=sys.stderr)
    if "summary_not_written" in summary:
        print(f"error: {os.path.join(a.out, 'summary.json')} not written: "
              f"{summary['summary_not_written']}", file=sys.stderr)
    return 1 if summary["failed"] or "stopped" in summary or "summary_not_written" in summary else 0


if __name__ == "__main__":
    sys.exit(main())
