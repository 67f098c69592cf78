"""Synthetic frame generation time per frame on one core: SynthFrames[i] end to end, and its
parts (grasp, render, noise), at 640 x 480 and 160 x 120.

Baseline in the same run: the renderer casting a ray through every pixel (cull=False) instead of
only through the parts' projected bounding boxes (the default, SPEC 10).

    python benchmarks/synth_frames.py [--frames 40] [--sizes 640x480,160x120]

Prints medians (ms) of wall time and of process CPU time (the latter is less sensitive to a
shared, loaded machine). Object ground truth uses the interim projection so that the timing does
not include the one-off sphere registration.
"""
import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from sgf_jax.data.synth import SynthConfig, SynthFrames  # noqa: E402
from sgf_jax.data.synth import render as render_mod  # noqa: E402


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def bench(width, height, frames):
    cfg = SynthConfig(width=width, height=height, sphere_level=2, sphere_method="project")
    src = SynthFrames(cfg, "train")
    src[0]  # warm-up: objects, caches
    rows = {k: [] for k in ("frame", "scene", "render", "render_full", "noise")}
    for i in range(1, frames + 1):
        _, w, c = _timed(lambda: src[i])
        rows["frame"].append((w, c))
        sc, w, c = _timed(lambda: src.scene(i))
        rows["scene"].append((w, c))
        parts = [(sc["hand_verts"], src.hand_faces, 1), (sc["obj_mesh_verts"], sc["obj"].mesh.faces, 2)]
        clean, w, c = _timed(lambda: render_mod.render_depth(parts, src.K, height, width))
        rows["render"].append((w, c))
        _, w, c = _timed(lambda: render_mod.render_depth(parts, src.K, height, width, cull=False))
        rows["render_full"].append((w, c))
        rng = np.random.default_rng(i)
        _, w, c = _timed(lambda: render_mod.sensor_noise(rng, clean, cfg))
        rows["noise"].append((w, c))
    med = {k: np.median(np.array(v), axis=0) * 1e3 for k, v in rows.items()}
    print(f"{width}x{height}, {frames} frames (median ms, wall / cpu):")
    for k, (w, c) in med.items():
        print(f"  {k:12s} {w:7.1f} / {c:7.1f}")
    ratio = med["render_full"][1] / max(med["render"][1], 1e-9)
    print(f"  ray culling speed-up over every-pixel rays (cpu): {ratio:.1f}x")
    return med


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sizes", default="640x480,160x120")
    args = ap.parse_args()
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.split("x"))
        bench(w, h, args.frames)


if __name__ == "__main__":
    main()
