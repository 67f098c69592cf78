"""Object approximation benchmark (issue 6): speed of batched registration and fit quality.

    python benchmarks/register.py [--level 4] [--iters 2000] [--timing-iters 10] [--reps 3]
                                  [--skip-quality] [--skip-timing]
    python benchmarks/register.py --first-use [--level 2 --iters 200]

1. Timing: 20 objects (the procedural YCB-like library, topped up with trimesh primitives) at the
   given level and the reference settings (5,000 samples). Median seconds per iteration of one
   compiled program registering all 20 at once (vmap) vs one object at a time (the same program
   at batch 1, looped over the 20 objects), after warm-up; the implied time for `--iters`. The
   batched program also with its host-side nearest-neighbour searches on one thread
   (`approximation.KDTREE_THREADS = 1`) against the default (every CPU), in the same run.
2. Quality: the library objects registered in one batch for `--iters` iterations (measured wall
   time), with the fit quality (symmetric Chamfer and p95 in mm, `approximation.fit_quality`) at
   a few checkpoints along the way (3,000 samples) and at the end (10,000 samples).
3. `--first-use`: what a first run of the synthetic source pays before its first example: the
   objects of its train and val splits (configs/synth.py: `--level 2 --iters 200` is the tiny
   config's setting) registered from an empty cache, split by split as SynthFrames does, wall
   seconds including compilation and the fit-quality checks. Compare commits by running it in
   alternating processes (one compilation per process is part of what it measures).
"""
import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.objects import approximation as ap


def library_meshes():
    """{name: (verts, faces)} of sgf_jax.objects.library, or trimesh primitives if it is absent."""
    try:
        from sgf_jax.objects import library
    except ImportError:
        return {}
    return {n: (np.asarray(library.get_object(n).mesh.vertices),
                np.asarray(library.get_object(n).mesh.faces)) for n in library.OBJECT_NAMES}


def primitive_meshes():
    """A few primitives in the YCB size range (mm)."""
    c = trimesh.creation
    ms = {"prim_box": c.box((60.0, 120.0, 180.0)),
          "prim_cylinder": c.cylinder(radius=40.0, height=120.0, sections=48),
          "prim_capsule": c.capsule(height=100.0, radius=25.0),
          "prim_cone": c.cone(radius=50.0, height=110.0, sections=48),
          "prim_annulus": c.annulus(r_min=25.0, r_max=45.0, height=60.0, sections=48),
          "prim_sphere": c.icosphere(3, radius=45.0)}
    return {n: (np.asarray(m.vertices), np.asarray(m.faces)) for n, m in ms.items()}


def normalised(meshes):
    out = []
    for v, f in meshes:
        v, f = ap.validate_mesh("benchmark", v, f)
        sc, t = ap.unit_ball_transform(v)
        out.append(((v - t) / sc, f))
    return out


def seconds_per_iter(run, opt, nverts, normed, chunk, reps, target=None):
    """Median wall seconds per iteration of `run` on these targets (after a warm-up call)."""
    b = len(normed)
    target = target if target is not None else ap.pad_targets(normed)
    disp = jnp.zeros((b, nverts, 3), jnp.float32)
    state = (disp, jax.vmap(opt.init)(disp))
    keys = jax.vmap(lambda i: jax.random.split(jax.random.key(i), chunk))(jnp.arange(b))
    active = jnp.ones((b, chunk), bool)
    state = jax.block_until_ready(run(*state, keys, active, target))[:2]  # compile + warm up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        state = jax.block_until_ready(run(*state, keys, active, target))[:2]
        times.append((time.perf_counter() - t0) / chunk)
    return float(np.median(times))


def timing(meshes, s, chunk, reps):
    tmpl = ap.make_template(*icosphere(s.level))
    opt, run = ap.make_runner(tmpl, s, ap.resolve_nn(s.nn))
    normed = normalised(meshes)
    padded = ap.pad_targets(normed)  # same padded sizes for both, so one compile each
    batched = seconds_per_iter(run, opt, len(tmpl.verts), normed, chunk, reps, padded)
    threads, ap.KDTREE_THREADS = ap.KDTREE_THREADS, 1
    try:
        one_thread = seconds_per_iter(run, opt, len(tmpl.verts), normed, chunk, reps, padded)
    finally:
        ap.KDTREE_THREADS = threads
    single = 0.0
    for i in range(len(normed)):
        one = ap.Target(*[a[i:i + 1] for a in padded])
        single += seconds_per_iter(run, opt, len(tmpl.verts), normed[i:i + 1], chunk, reps, one)
    return batched, one_thread, single


def first_use(level: int, iters: int) -> None:
    """The synthetic source's train and val objects registered from an empty cache (wall s)."""
    import tempfile

    from sgf_jax.data.synth.config import SynthConfig
    from sgf_jax.data.synth.frames import split_object_ids
    from sgf_jax.objects import library
    cfg = SynthConfig()
    with tempfile.TemporaryDirectory() as cache:
        total = 0.0
        for split in ("train", "val"):
            ids = split_object_ids(cfg.split_objects(split)).tolist()
            meshes = {n: (np.asarray(library.get_object(n).mesh.vertices),
                          np.asarray(library.get_object(n).mesh.faces)) for n in ids}
            t0 = time.perf_counter()
            res = ap.approximate_cached_many(meshes, level=level, iters=iters, cache_dir=cache)
            dt = time.perf_counter() - t0
            total += dt
            print(f"  {split:5s} {len(ids):2d} objects: {dt:6.1f} s  (mean Chamfer "
                  f"{np.mean([r.chamfer_mm for r in res.values()]):.3f} mm)", flush=True)
        print(f"  first use, train + val: {total:.1f} s (level {level}, {iters} iterations, "
              f"{getattr(ap, 'KDTREE_THREADS', 1)} nearest-neighbour thread(s))")


def quality(names, meshes, s, checkpoints, chunk=50):
    """Batched registration with fit quality at the checkpoints; returns (rows, wall seconds)."""
    tmpl_v, tmpl_f = icosphere(s.level)
    tmpl = ap.make_template(tmpl_v, tmpl_f)
    opt, run = ap.make_runner(tmpl, s, ap.resolve_nn(s.nn))
    checked = [ap.validate_mesh(n, v, f) for n, (v, f) in zip(names, meshes)]
    frames = [ap.unit_ball_transform(v) for v, _ in checked]
    target = ap.pad_targets([((v - t) / sc, f) for (v, f), (sc, t) in zip(checked, frames)])
    b = len(names)
    disp = jnp.zeros((b, len(tmpl_v), 3), jnp.float32)
    opt_state = jax.vmap(opt.init)(disp)
    base = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(s.seed), i))(jnp.arange(b))
    curve, done, opt_time = {}, 0, 0.0
    t_start = time.perf_counter()
    while done < s.iters:
        keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, done), chunk))(base)
        active = jnp.broadcast_to(jnp.arange(chunk) < min(chunk, s.iters - done), (b, chunk))
        t0 = time.perf_counter()
        disp, opt_state, _ = jax.block_until_ready(run(disp, opt_state, keys, active, target))
        opt_time += time.perf_counter() - t0
        done += min(chunk, s.iters - done)
        if done in checkpoints or done == s.iters:
            n = s.eval_samples if done == s.iters else 3000
            d = np.asarray(disp, np.float64)
            curve[done] = [ap.fit_quality(sc * (tmpl_v + d[i]) + t, tmpl_f, *checked[i], n=n,
                                          seed=i) for i, (sc, t) in enumerate(frames)]
            print(f"  after {done:5d} iterations ({time.perf_counter() - t_start:.0f} s): mean "
                  f"Chamfer {np.mean([c for c, _ in curve[done]]):.3f} mm; per object: "
                  + ", ".join(f"{nm} {c:.2f}/{q:.1f}" for nm, (c, q) in zip(names, curve[done])),
                  flush=True)
    return curve, time.perf_counter() - t_start, opt_time


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--level", type=int, default=4)
    p.add_argument("--iters", type=int, default=2000)
    p.add_argument("--num-objects", type=int, default=20)
    p.add_argument("--timing-iters", type=int, default=10, help="iterations per timed call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--skip-timing", action="store_true")
    p.add_argument("--skip-quality", action="store_true")
    p.add_argument("--first-use", action="store_true",
                   help="only the synthetic source's first-use registration (empty cache)")
    args = p.parse_args()
    if args.first_use:
        print(f"backend {jax.default_backend()}; first use of the synthetic source's objects:")
        first_use(args.level, args.iters)
        return
    s = ap.RegisterSettings(level=args.level, iters=args.iters)
    lib = library_meshes()
    prims = primitive_meshes()
    pool = {**lib, **prims}
    names = list(pool)[:args.num_objects]
    while len(names) < args.num_objects:  # repeat if the pool is small
        names.append(names[len(names) % len(pool)])
    print(f"backend {jax.default_backend()}, {jax.device_count()} device(s); level {s.level} "
          f"({len(icosphere(s.level)[0])} vertices), {s.num_samples} samples, nn {ap.resolve_nn(s.nn)}")

    if not args.skip_timing:
        batched, one_thread, single = timing([pool[n] for n in names], s, args.timing_iters, args.reps)
        print(f"\n{len(names)} objects, median s/iteration (over {args.reps} x "
              f"{args.timing_iters} iterations):")
        print(f"  batched (one vmapped program): {batched:.3f} s/it "
              f"-> {batched * s.iters / 60:.1f} min for {s.iters} iterations")
        print(f"  one by one (batch-1 program x {len(names)}): {single:.3f} s/it "
              f"-> {single * s.iters / 60:.1f} min")
        print(f"  ratio one-by-one / batched: {single / batched:.2f}x")
        print(f"  batched, nearest neighbours on 1 thread: {one_thread:.3f} s/it; on "
              f"{ap.KDTREE_THREADS}: {batched:.3f} s/it -> {one_thread / batched:.2f}x")

    if not args.skip_quality:
        qnames = list(lib) or list(prims)
        print(f"\nquality: {len(qnames)} {'library' if lib else 'primitive'} objects, "
              f"{s.iters} iterations, one batch")
        checkpoints = {c for c in (250, 500, 1000) if c < s.iters}
        curve, wall, opt_time = quality(qnames, [pool[n] for n in qnames], s, checkpoints)
        final = curve[s.iters]
        print(f"  wall {wall:.0f} s (optimisation {opt_time:.0f} s, the rest fit-quality checks)")
        print(f"\n{'object':<20} " + " ".join(f"{f'@{c}':>8}" for c in sorted(curve))
              + f" {'p95 mm':>8}")
        for i, n in enumerate(qnames):
            print(f"{n:<20} " + " ".join(f"{curve[c][i][0]:8.3f}" for c in sorted(curve))
                  + f" {final[i][1]:8.3f}")
        print(f"{'mean':<20} " + " ".join(f"{np.mean([x for x, _ in curve[c]]):8.3f}"
                                          for c in sorted(curve))
              + f" {np.mean([x for _, x in final]):8.3f}")
        ok = np.mean([x for x, _ in final]) <= 2.0
        print(f"goal mean Chamfer <= 2 mm: {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
