"""Register object meshes to the icosphere topology (SPEC 5) and save them.

    python -m sgf_jax.objects.register --meshes PATHS_OR_DIR [...] --out objects.npz \
        [--level 4] [--iters 2000] [--units mm|cm|m]

Writes OUT (npz: names, verts (B,V,3) mm object frame, faces (F,3), scale (B,), translation (B,3),
chamfer_mm (B,), p95_mm (B,), level, iters), one PNG per object (target vs approximation) in
OUT's folder under `<stem>_png/`, and prints a per-object table.
"""
import argparse
import pathlib
import sys

import numpy as np

from sgf_jax.config import count
from sgf_jax.io.files import atomic_write, unwritable_folder

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def find_meshes(paths) -> list[pathlib.Path]:
    """Files as given, folders expanded recursively to their mesh files (sorted)."""
    out = []
    for p in map(pathlib.Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.rglob("*") if f.suffix.lower() in MESH_SUFFIXES)
            if not found:
                raise ValueError(f"--meshes: folder {p} holds no mesh files {MESH_SUFFIXES}")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise ValueError(f"--meshes: {p} does not exist")
    return out


def mesh_name(path: pathlib.Path, root_names: set) -> str:
    """YCB-style trees (NAME/textured_simple.obj) are named after the folder."""
    return path.parent.name if path.stem in root_names else path.stem


def load_mesh(path: pathlib.Path):
    """-> (verts (V,3) float64, faces (F,3) int64) of a mesh file (scenes are concatenated)."""
    import trimesh
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"mesh {path}: cannot be read ({e})") from e
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def save_picture(path, name, target, approx_verts, faces, chamfer, p95):
    """Target mesh vs its icosphere approximation, side by side (matplotlib, Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from sgf_jax.io.files import savefig_atomic

    tv, tf = target
    lo = np.minimum(tv.min(0), approx_verts.min(0))
    hi = np.maximum(tv.max(0), approx_verts.max(0))
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    fig = plt.figure(figsize=(10, 5))
    for i, (title, v, f, color) in enumerate([("target", tv, tf, "tab:orange"),
                                              ("approximation", approx_verts, faces, "tab:blue")]):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(v[f], facecolor=color, edgecolor="k",
                                             linewidths=0.05, alpha=0.9))
        ax.set(xlim=(c[0] - r, c[0] + r), ylim=(c[1] - r, c[1] + r), zlim=(c[2] - r, c[2] + r),
               xlabel="x mm", ylabel="y mm", zlabel="z mm", title=title)
        ax.view_init(elev=25, azim=35)
    fig.suptitle(f"{name}: Chamfer {chamfer:.2f} mm, p95 {p95:.2f} mm")
    savefig_atomic(fig, path, dpi=90)


def format_table(names, results) -> str:
    rows = [f"{'object':<28} {'chamfer mm':>10} {'p95 mm':>8} {'scale mm':>9}"]
    for n, r in zip(names, results):
        rows.append(f"{n:<28} {r.chamfer_mm:>10.3f} {r.p95_mm:>8.3f} {r.scale:>9.2f}")
    ch = np.array([r.chamfer_mm for r in results])
    rows.append(f"{'mean':<28} {ch.mean():>10.3f} {np.mean([r.p95_mm for r in results]):>8.3f}")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sgf_jax.objects.register",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--meshes", nargs="+", required=True, help="mesh files or folders")
    parser.add_argument("--out", required=True, help="output .npz")
    parser.add_argument("--level", type=int, default=4, help="icosphere level (4 = 2562 verts)")
    parser.add_argument("--iters", type=count(1), default=2000)
    parser.add_argument("--samples", type=count(1), default=5000, help="Chamfer samples per surface")
    parser.add_argument("--units", choices=sorted(UNITS_TO_MM), default="mm",
                        help="units of the input meshes (YCB models are in m)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-png", action="store_true")
    args = parser.parse_args(argv)
    why = unwritable_folder(pathlib.Path(args.out).absolute().parent)
    if why:  # now, not after minutes of registration
        print(f"error: --out {args.out}: {why}", file=sys.stderr)
        return 2

    from sgf_jax.objects import approximation as ap

    try:
        paths = find_meshes(args.meshes)
        names = [mesh_name(p, {"textured_simple", "textured", "model", "nontextured"})
                 for p in paths]
        meshes = [load_mesh(p) for p in paths]
        meshes = [(v * UNITS_TO_MM[args.units], f) for v, f in meshes]
        settings = ap.RegisterSettings(num_samples=args.samples)
        results = ap.register(meshes, level=args.level, iters=args.iters, seed=args.seed,
                              names=[str(p) for p in paths], settings=settings, progress=True)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    out = pathlib.Path(args.out)
    _, faces = ap.icosphere(args.level)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(out, "wb") as f:  # whole or not at all
            np.savez(f, names=np.array(names), verts=np.stack([r.verts for r in results]), faces=faces,
                     scale=np.array([r.scale for r in results], np.float32),
                     translation=np.stack([r.translation for r in results]),
                     chamfer_mm=np.array([r.chamfer_mm for r in results], np.float32),
                     p95_mm=np.array([r.p95_mm for r in results], np.float32),
                     level=args.level, iters=args.iters)
    except OSError as e:
        print(format_table(names, results))  # the registration's figures, at least
        print(f"error: {e}", file=sys.stderr)
        return 1
    if not args.no_png:
        png_dir = out.parent / f"{out.stem}_png"
        png_dir.mkdir(exist_ok=True)
        for n, m, r in zip(names, meshes, results):
            save_picture(png_dir / f"{n}.png", n, m, r.verts, faces, r.chamfer_mm, r.p95_mm)
        print(f"pictures: {png_dir}")
    print(format_table(names, results))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
