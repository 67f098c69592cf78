"""Inference latency of the exported artifact (sgf_jax.export) vs the in-process model.

    python benchmarks/inference.py                                   # tiny config, batch 1 and 8
    python benchmarks/inference.py --config configs/synth.py:paper --batches 1
    python benchmarks/inference.py --artifact DIR                    # an artifact exported from a run

Without --artifact, the config's HandObjectNet is initialised (random weights: latency does not
depend on their values) and exported to a temporary folder with sgf_jax.inference.exporter, for
this CPU. Then, on identical random voxel inputs, it times (median of --reps calls, after one
warm-up call that compiles) the loaded artifact (artifact.load(DIR)(vd_pose, vd_shape, center):
numpy in, numpy out; on CPU its program with the C++ kernels where it carries one and they build),
the same artifact's portable program ('artifact portable', when the first ran the kernels), the
in-process jitted HandObjectNet.infer with conv_impl 'auto', and, as the baseline, the same with
XLA's native conv3d ('xla'; --no-xla to skip), all in this run. The artifact is loaded in this
process, which has run sgf_jax: it reuses sgf_jax's kernels (the same source) instead of building
its own; a process without sgf_jax builds them once per machine (artifact.py).

--cli N: also the whole command a user runs on one depth frame, `python -m sgf_jax.infer` (start-up,
loading, the model's compile, the crop, the forward, meshes and preview written), N runs of each
form in turns, in fresh processes, on a synthetic frame of the config's size: with XLA's
persistent compilation cache off (--compilation-cache=) and on (a temporary cache folder, filled
by one warm-up run beforehand; the kernels are built by a warm-up run too). Medians and the ratio.

--folder N: `python -m sgf_jax.infer` on a folder of N synthetic frames, --no-preview, once per
--folder-batches size (default 1,4,8: frames per model call), in turns, fresh processes, the
compilation cache warm (one warm-up run of each size first): wall seconds, frames/s and the ratio
against batch 1 measured in the same run.

--preview N: infer's picture of one frame (evaluate.pictures.frame_preview: depth + projected
meshes, 3D view) on a synthetic frame and the artifact's outputs for it, N times each in turns:
the fixed layout (what infer writes) vs matplotlib's tight layout (tight_layout=True). Medians and
the ratio.
"""
from __future__ import annotations

import argparse
import copy
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from _timing import median_ms
from sgf_jax import config as config_lib
from sgf_jax.inference import artifact as artifact_lib


def _inputs(pose_grid: int, shape_grid: int, batch: int, cube: float) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {"vd_pose": (rng.random((batch,) + (pose_grid,) * 3) < 0.03).astype(np.uint8),
            "vd_shape": (rng.random((batch,) + (shape_grid,) * 3) < 0.05).astype(np.uint8),
            "center": rng.normal(0, 50, (batch, 3)).astype(np.float32) + [0, 0, 500],
            "cube": np.full((batch,), cube, np.float32)}


def in_process(task, variables, impl: str):
    """The jitted camera-frame inference function of ``task`` with conv_impl ``impl``."""
    from sgf_jax.inference.exporter import camera_function, flatten_variables
    from sgf_jax.models.pipeline import make_infer
    from sgf_jax.training.task import build_model

    config = config_lib.apply_overrides(copy.deepcopy(task.config), [f"model.conv_impl={impl}"])
    fn = jax.jit(camera_function(make_infer(build_model(config, task.model_assets))))
    flat = jax.device_put(flatten_variables(variables))
    return lambda inputs: jax.block_until_ready(fn(flat, inputs))


def _synth_frames(config, n: int, folder: str):
    """n val-split synthetic depth frames of the config's size saved as .npy in folder -> intrinsics."""
    from sgf_jax.data import sources, synth

    src = sources.make_source("synth", "val", synth_config=synth.SynthConfig(
        height=config.data.image_height, width=config.data.image_width, sphere_level=2, sphere_iters=200))
    os.makedirs(folder, exist_ok=True)
    for i in range(n):
        frame = src[i]
        np.save(os.path.join(folder, f"{i:04d}.npy"), frame["depth"])
    K = frame["K"]
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


def _time_infer(forms: dict, reps: int) -> tuple[dict, dict, dict]:
    """`python -m sgf_jax.infer` with each form's arguments, one warm-up run each, then `reps` runs
    of every form in turns, fresh processes -> (warm-up s, times s, medians s) per form."""
    import statistics
    import subprocess
    import sys

    def run(args) -> float:
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sgf_jax.infer", *args], check=True, capture_output=True)
        return time.perf_counter() - t

    warm = {name: run(args) for name, args in forms.items()}
    times = {name: [] for name in forms}
    for _ in range(reps):
        for name, args in forms.items():
            times[name].append(run(args))
    return warm, times, {name: statistics.median(ts) for name, ts in times.items()}


def time_cli(art_dir: str, config, reps: int) -> None:
    """`python -m sgf_jax.infer` wall seconds, compilation cache off vs on (see the docstring)."""
    work = tempfile.mkdtemp(prefix="sgf_infer_cli_")
    intrinsics = _synth_frames(config, 1, work)
    common = ["--model", art_dir, "--depth", os.path.join(work, "0000.npy"), "--intrinsics", intrinsics,
              "--out", os.path.join(work, "out")]
    warm, times, med = _time_infer({"cache off": [*common, "--compilation-cache="],
                                    "cache on": [*common, "--compilation-cache", os.path.join(work, "xla")]}, reps)
    for name, ts in times.items():
        print(f"python -m sgf_jax.infer, 1 frame, {name:9s}: median {med[name]:6.2f} s "
              f"({', '.join(f'{t:.2f}' for t in ts)}; warm-up run {warm[name]:.2f} s)")
    print(f"cache on vs off: {med['cache off'] / med['cache on']:.2f}x faster")


def time_folder(art_dir: str, config, n: int, batches: list[int], reps: int) -> None:
    """`python -m sgf_jax.infer` on a folder of n frames per batch size (see the docstring)."""
    work = tempfile.mkdtemp(prefix="sgf_infer_folder_")
    intrinsics = _synth_frames(config, n, os.path.join(work, "frames"))
    forms = {b: ["--model", art_dir, "--depth", os.path.join(work, "frames"), "--intrinsics", intrinsics,
                 "--out", os.path.join(work, f"out{b}"), "--no-preview", "--batch-size", str(b),
                 "--compilation-cache", os.path.join(work, "xla")] for b in batches}
    warm, times, med = _time_infer(forms, reps)
    for b, ts in times.items():
        ratio = f"  {med[batches[0]] / med[b]:.2f}x vs batch {batches[0]}" if b != batches[0] else ""
        print(f"python -m sgf_jax.infer, {n} frames, --batch-size {b:2d}: median {med[b]:6.2f} s "
              f"({n / med[b]:5.1f} frames/s; {', '.join(f'{t:.2f}' for t in ts)}; warm-up {warm[b]:.2f} s){ratio}")


def time_preview(art, config, reps: int) -> None:
    """frame_preview with the fixed vs the tight layout (see the docstring)."""
    import statistics

    from sgf_jax.evaluate import pictures
    from sgf_jax.inference import frames

    work = tempfile.mkdtemp(prefix="sgf_preview_")
    intrinsics = _synth_frames(config, 1, work)
    depth = np.load(os.path.join(work, "0000.npy"))
    K = frames.intrinsics_matrix(intrinsics)
    center = frames.estimate_center(depth, K, art.cube_mm)
    grids = frames.voxel_grids(depth, K, center.xyz, art.cube_mm, art.pose_grid, art.shape_grid)
    out = art(grids.vd_pose[None], grids.vd_shape[None], center.xyz[None])
    hand = out.get("hand_verts_refined", out["hand_verts"])[0]
    obj = out.get("obj_verts_refined", out["obj_verts"])[0]
    joints = out.get("hand_joints", out.get("pose_joints"))[0]
    forms = {"fixed layout": False, "tight layout": True}

    def draw(tight):
        t = time.perf_counter()
        pictures.frame_preview(os.path.join(work, "preview.png"), depth, K, hand, art.hand_faces, obj,
                               art.obj_faces, joints, title="0000.npy", tight_layout=tight,
                               fsync=False)  # as infer writes it
        return time.perf_counter() - t

    for tight in forms.values():
        draw(tight)  # warm-up (fonts, the 3D axes' first draw)
    times = {name: [] for name in forms}
    for _ in range(reps):
        for name, tight in forms.items():
            times[name].append(draw(tight))
    med = {name: 1e3 * statistics.median(ts) for name, ts in times.items()}
    for name in forms:
        print(f"frame_preview, {len(art.hand_faces)} + {len(art.obj_faces)} faces, {name}: median {med[name]:6.1f} ms")
    print(f"fixed vs tight layout: {med['tight layout'] / med['fixed layout']:.2f}x faster")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synth.py:tiny")
    p.add_argument("--artifact", default="", help="time this artifact folder instead of exporting one")
    p.add_argument("--batches", default="1,8")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--no-xla", action="store_true", help="skip the native-conv3d in-process baseline")
    p.add_argument("--cli", type=int, default=0, metavar="N",
                   help="also time N runs of python -m sgf_jax.infer, compilation cache off vs on")
    p.add_argument("--folder", type=int, default=0, metavar="N",
                   help="also time python -m sgf_jax.infer on a folder of N frames per --folder-batches size")
    p.add_argument("--folder-batches", default="1,4,8")
    p.add_argument("--folder-reps", type=int, default=3)
    p.add_argument("--preview", type=int, default=0, metavar="N",
                   help="also time N pictures of one frame, fixed vs tight layout")
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, load average "
          f"{os.getloadavg()[0]:.2f} at start")
    task = variables = None
    if args.artifact:
        art_dir = args.artifact
    else:
        from sgf_jax.inference.export_run import artifact_spec
        from sgf_jax.inference.exporter import export_artifact
        from sgf_jax.models.pipeline import make_infer
        from sgf_jax.training.task import build_task

        config = config_lib.load_config(args.config)
        task = build_task(config)
        example = jax.tree.map(jnp.asarray, task.example_batch(1))
        variables = jax.jit(task.init)(jax.random.PRNGKey(0), example)
        art_dir = tempfile.mkdtemp(prefix="sgf_artifact_")
        t = time.perf_counter()
        export_artifact(art_dir, make_infer(task.model), variables,
                        artifact_spec(config, task.hand_faces, task.obj_faces, (jax.default_backend(),)))
        print(f"exported {args.config} to {art_dir} in {time.perf_counter() - t:.1f} s")
    arts = {"artifact": artifact_lib.load(art_dir)}
    print(f"artifact: CPU kernels {arts['artifact'].cpu_kernels}")
    if arts["artifact"].cpu_kernels == "on":  # and the same artifact's portable program
        arts["artifact portable"] = artifact_lib.load(art_dir, cpu_kernels=False)
    art = arts["artifact"]
    runs = dict.fromkeys(arts)
    if task is not None:
        runs["in-process auto"] = in_process(task, variables, "auto")
        if not args.no_xla:
            runs["in-process xla"] = in_process(task, variables, "xla")
    for b in (int(s) for s in args.batches.split(",")):
        inputs = _inputs(art.pose_grid, art.shape_grid, b, art.cube_mm)
        res = {}
        for name in runs:
            if name in arts:
                fn = lambda a=arts[name]: a(inputs["vd_pose"], inputs["vd_shape"], inputs["center"], inputs["cube"])
            else:
                fn = lambda f=runs[name]: f({k: jnp.asarray(v) for k, v in inputs.items()})
            res[name] = median_ms(fn, (), args.reps)
            base = res.get("in-process xla")
            ratio = f"  {base / res[name]:5.2f}x vs in-process xla" if base and name != "in-process xla" else ""
            print(f"batch {b:3d}  {name:17s} latency median {res[name]:9.1f} ms  "
                  f"{1e3 * b / res[name]:7.1f} frames/s{ratio}  [load {os.getloadavg()[0]:.1f}]",
                  flush=True)
        if "in-process auto" in res:
            print(f"batch {b:3d}  artifact / in-process auto = {res['artifact'] / res['in-process auto']:.2f}")
        if "artifact portable" in res:
            print(f"batch {b:3d}  artifact portable / artifact = {res['artifact portable'] / res['artifact']:.2f}")
    config = config_lib.load_config(args.config) if task is None else task.config
    if args.cli:
        time_cli(art_dir, config, args.cli)
    if args.preview:
        time_preview(art, config, args.preview)
    if args.folder:
        time_folder(art_dir, config, args.folder, [int(b) for b in args.folder_batches.split(",")], args.folder_reps)


if __name__ == "__main__":
    main()
