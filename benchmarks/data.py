"""Data pipeline throughput, examples/s on ONE core (in-process, no workers).

    python benchmarks/data.py [--frames 24] [--repeats 5] [--source synth|spheres] [--grids 32,88]

(a) synthetic generation + transform: source[i] (render the frame) -> crop -> example;
(b) from prepared shards: ShardSource[i] (ArrayRecord read + decode) -> example with augmentation,
    the training path; the per-example work of the shipped chain vs a straightforward baseline
    measured in the same run (geometry.voxelize at G and at g, np.packbits, every face sampled on
    its own barycentric grid: the obvious numpy implementation);
(c) the loader end to end from shards (batching included), 0 workers;
(d) the same with --workers grain worker processes: wall examples/s of the whole machine;
(e) `prepare.prepare` (generate, crop, write shards) with grain's default 16 reader threads vs the
    0 it uses.
Medians over `repeats` passes over the frames, wall time and this process's CPU time (examples
per CPU-second = per core; on a loaded shared machine the wall figure mostly measures the queue). Multiply by cores for a node's rate (workers scale
close to linearly: each example is independent).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: no BLAS threads behind our back
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import statistics
import tempfile
import time

import numpy as np

from sgf_jax.data import pipeline, prepare, raster, shards, sources
from sgf_jax.data import transforms as T
from sgf_jax.geometry import heatmaps, voxels


def baseline_example(crop, cfg, hand_faces, obj_faces, rng):
    """The straightforward chain (same outputs up to surface-sample order): the ratio's baseline."""
    A, t = T.sample_augmentation(cfg, rng)
    p = crop["points_q"].astype(np.float32) / T.QUANT @ A.T + t
    aug = lambda x: x @ A.T + t
    hv, ov = aug(crop["hand_verts"]), aug(crop["obj_verts"])
    out = {"vd_pose": voxels.pack_bits(voxels.voxelize(p, cfg.pose_grid)),
           "vd_shape": voxels.pack_bits(voxels.voxelize(p, cfg.g))}
    for name, v, f in (("vox_hand", hv, hand_faces), ("vox_obj", ov, obj_faces)):
        tri = v[f]  # (F, 3, 3)
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max()
        n = int(np.ceil(longest / (cfg.surface_spacing * 2 / cfg.g)))
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        w = np.stack([n - i[keep] - j[keep], i[keep], j[keep]], 1).astype(np.float32) / n
        out[name] = voxels.pack_bits(voxels.voxelize(np.einsum("pk,fkc->fpc", w, tri).reshape(-1, 3), cfg.g))
    out["hm_hand_factors"] = heatmaps.gaussian_factors(aug(crop["joints"]), cfg.g)
    out["hm_obj_factors"] = heatmaps.gaussian_factors(aug(crop["corners"]), cfg.g)
    return out


def per_example_ms(fn, n, repeats):
    """(wall, cpu) medians over repeats of the mean ms per call of fn(i), i < n (after a warm-up pass).

    cpu = this process's CPU time (time.process_time): on a shared, loaded machine it measures the
    work done, i.e. examples per core-second, where wall time also counts waiting for the core.
    """
    for i in range(n):
        fn(i)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            fn(i)
        wall.append((time.perf_counter() - t0) / n * 1e3)
        cpu.append((time.process_time() - c0) / n * 1e3)
    return np.array([statistics.median(wall), statistics.median(cpu)])


def row(name, ms, base_ms=None):
    """ms = (wall, cpu) per example; the ratio is against the baseline's CPU time."""
    ratio = f"  {base_ms[1] / ms[1]:5.1f}x vs baseline" if base_ms is not None else ""
    print(f"  {name:56s} wall {ms[0]:8.3f} ms  cpu {ms[1]:8.3f} ms  {1e3 / ms[1]:7.0f} ex/s/core{ratio}")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--source", default="synth")
    ap.add_argument("--grids", default="32,88")
    ap.add_argument("--workers", type=int, default=2, help="(d): grain worker processes (0 = skip)")
    ap.add_argument("--loader-records", type=int, default=4096, help="records in the loader's shard set (c)")
    args = ap.parse_args(argv)
    kwargs = {"sphere_method": "project"} if args.source == "synth" else {}
    src = sources.make_source(args.source, "train", **kwargs)
    n = args.frames
    frames = [src[i] for i in range(n)]  # warm caches (object library, spheres)
    print(f"source {args.source} ({frames[0]['depth'].shape[1]}x{frames[0]['depth'].shape[0]}), "
          f"{n} frames, {args.repeats} repeats, medians; 1 process, in-process (no workers)")
    crop_cfg = T.TransformConfig(on_empty="skip")
    crops = [T.crop_frame(f, crop_cfg) for f in frames]
    print(f"  points in the crop: median {int(np.median([len(c['points_q']) for c in crops]))}")
    with tempfile.TemporaryDirectory() as tmp:
        meta = prepare.prepare(src, f"{tmp}/shards", num=n, cfg=crop_cfg, progress=False,
                               meta={"split": "train"})
        shard_src = sources.ShardSource("train", path=f"{tmp}/shards")
        print(f"  shard bytes per record: {sum((p.stat().st_size) for p in shard_src.path.glob('*.array_record')) / meta['num_records']:.0f}")
        # The loader reads a realistically sized shard set (the n crops cycled to --loader-records):
        # grain's shuffle (index_shuffle) costs ~0.7 ms per record over 16 records, ~8 us over 1e5.
        with shards.ShardWriter(f"{tmp}/big", args.loader_records, records_per_shard=1024) as w:
            for i in range(args.loader_records):
                w.write(crops[i % n])
            w.close(dict(meta, num_records=args.loader_records), src.hand_faces, src.obj_faces)
        gen_ms = per_example_ms(lambda i: src[i], n, max(1, args.repeats // 2))
        row("(a0) synthetic frame generation alone (render)", gen_ms)
        prep = {}
        for threads in (16, 0):  # grain's default reader-thread count, and prepare's 0
            times = []
            for r in range(max(1, args.repeats // 2)):
                t0, c0 = time.perf_counter(), time.process_time()
                prepare.prepare(src, f"{tmp}/prep{threads}-{r}", num=n, cfg=crop_cfg,
                                progress=False, meta={"split": "train"}, read_threads=threads)
                times.append(((time.perf_counter() - t0) / n * 1e3, (time.process_time() - c0) / n * 1e3))
            prep[threads] = tuple(statistics.median(t[k] for t in times) for k in (0, 1))
        row("(e) prepare, baseline: grain's 16 reader threads", prep[16])
        row("    prepare as shipped: 0 reader threads", prep[0], prep[16])
        for G in [int(x) for x in args.grids.split(",")]:
            cfg = T.TransformConfig(pose_grid=G, augment=True)
            tf = T.Transform(cfg, src.hand_faces, src.obj_faces)
            rng = np.random.default_rng(0)
            print(f"grid {G}/{G // 2}:")
            chain_ms = per_example_ms(lambda i: tf(frames[i], rng), n, args.repeats)
            row("(a) generation + transform (= a0 + this)", gen_ms + chain_ms)
            row("    transform from a frame (crop + example)", chain_ms)
            read_ms = per_example_ms(lambda i: shard_src[i], n, args.repeats)
            base_ms = per_example_ms(lambda i: baseline_example(
                crops[i], cfg, src.hand_faces, src.obj_faces, rng), n, args.repeats)
            ex_ms = per_example_ms(lambda i: T.make_example(
                crops[i], cfg, tf.hand_sampler, tf.obj_sampler, rng), n, args.repeats)
            row("    baseline: straightforward example from a crop", base_ms)
            row("    shipped: make_example from a crop", ex_ms, base_ms)
            row("    shard read + decode alone", read_ms)
            M = np.eye(3, dtype=np.float32) * np.float32(G / 2 / T.QUANT)
            b = np.full(3, G / 2, np.float32)
            vd_ms = per_example_ms(lambda i: raster.occupancy_affine(crops[i]["points_q"], M, b, G, half=True),
                                   n, args.repeats)
            sp = cfg.surface_spacing * 2 / cfg.g
            surf_ms = per_example_ms(lambda i: (
                raster.occupancy_cube(tf.hand_sampler(crops[i]["hand_verts"], sp), cfg.g),
                raster.occupancy_cube(tf.obj_sampler(crops[i]["obj_verts"], sp), cfg.g)),
                n, args.repeats)
            n_surf = np.median([len(tf.hand_sampler(c["hand_verts"], sp)) + len(tf.obj_sampler(c["obj_verts"], sp))
                                for c in crops])
            row("      of which V_D at G and g", vd_ms)
            row(f"      of which surface targets ({int(n_surf)} samples)", surf_ms)
            row("(b) from shards: read + decode + make_example", read_ms + ex_ms, read_ms + base_ms)
            dcfg = pipeline.DataConfig(source="shards", split="train", source_kwargs={"path": f"{tmp}/big"},
                                       batch_size=8, shard_by_process=False, read_threads=0)
            with pipeline.make_iterator(dcfg, cfg) as it:
                loader_ms = per_example_ms(lambda i: next(it), 16, args.repeats) / 8
            row(f"(c) loader from shards ({args.loader_records} records), 0 workers, batch 8", loader_ms)
            if args.workers:
                wcfg = dataclasses.replace(dcfg, num_workers=args.workers, worker_buffer_size=8)
                with pipeline.make_iterator(wcfg, cfg) as it:
                    for _ in range(32):  # start the workers, fill their buffers
                        next(it)
                    t0, nb = time.perf_counter(), 64
                    for _ in range(nb):
                        next(it)
                    wall = (time.perf_counter() - t0) / (nb * 8) * 1e3
                print(f"  (d) loader, {args.workers} worker processes, batch 8: wall {wall:.3f} ms per example = "
                      f"{1e3 / wall:.0f} examples/s for the whole machine ({os.cpu_count()} cores, the consumer included)")


if __name__ == "__main__":
    main()
