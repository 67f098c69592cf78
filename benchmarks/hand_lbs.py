"""Hand skinning (sgf_jax.hands.base.lbs, numpy) on the procedural hand, one core: the synthetic
grasp search (data/synth/grasp._close) skins the hand once per finger-closing step, ~30 times a
frame.

Forms, timed in the same run: the baseline, numpy array operations with the world transforms
composed joint by joint (15 steps for MANO's tree), the cross-product matrix stacked element by
element and the vertices transformed by a batched 3x3 matmul (sgf_jax before session 13); the
array form jnp runs (base._lbs_levels: a tree level at a time, 3 levels), here on numpy; and
what numpy inputs run now, the compiled loop (hands.lbs_numba).

    python benchmarks/hand_lbs.py [--reps 15] [--calls 200] [--batch 1,32]

Prints the median over `reps` of the mean microseconds per call (of `calls` calls), per batch
size, and the ratio. The forms agree to 1e-9 mm (checked here; tests/hands/test_lbs.py checks
lbs against a homogeneous-transform chain).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from sgf_jax.hands import get_hand_model  # noqa: E402
from sgf_jax.hands.base import _lbs_levels, lbs, tree_levels  # noqa: E402


def _skew_stacked(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1),
                     np.stack([-y, x, o], -1)], -2)


def _rodrigues_baseline(aa):
    t2 = np.sum(aa * aa, axis=-1)[..., None, None]
    small = t2 < 1e-12
    t2s = np.where(small, 1.0, t2)
    t = np.sqrt(t2s)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / t2s)
    k = _skew_stacked(aa)
    return np.eye(3) + a * k + b * (k @ k)


def lbs_joint_by_joint(v_shaped, joints_rest, pose, weights, parents):
    """The baseline: one joint of the tree at a time."""
    rot = _rodrigues_baseline(pose)
    g_rot, g_t = [rot[..., 0, :, :]], [joints_rest[..., 0, :]]
    for k in range(1, len(parents)):
        p = int(parents[k])
        g_rot.append(g_rot[p] @ rot[..., k, :, :])
        offset = joints_rest[..., k, :] - joints_rest[..., p, :]
        g_t.append((g_rot[p] @ offset[..., None])[..., 0] + g_t[p])
    g_rot, g_t = np.stack(g_rot, axis=-3), np.stack(g_t, axis=-2)
    a_t = g_t - (g_rot @ joints_rest[..., None])[..., 0]
    batch = g_rot.shape[:-3]
    a = np.concatenate([g_rot.reshape(batch + (-1, 9)), a_t], axis=-1)
    blend = np.asarray(weights, dtype=v_shaped.dtype) @ a
    v_rot = blend[..., :9].reshape(blend.shape[:-1] + (3, 3))
    return (v_rot @ v_shaped[..., None])[..., 0] + blend[..., 9:], g_t


def bench(batch: int, reps: int, calls: int):
    hand = get_hand_model("procedural")
    rng = np.random.default_rng(0)
    shape = (batch,) if batch > 1 else ()
    v_shaped = hand.shaped(rng.normal(0.0, 1.0, shape + (3,)))
    j_rest = np.einsum("jv,...vi->...ji", hand.joint_regressor.astype(np.float64), v_shaped)
    pose = rng.normal(0.0, 0.4, shape + (16, 3))
    args = (v_shaped, j_rest, pose, hand.weights, hand.parents)
    levels = tree_levels(tuple(hand.parents.tolist()))
    forms = {"joint by joint (baseline)": lbs_joint_by_joint,
             "array form, by tree level": lambda *a: _lbs_levels(np, *a[:4], *levels),
             "compiled loop (lbs)": lbs}
    ref = lbs_joint_by_joint(*args)
    err = max(float(np.abs(a - b).max()) for fn in forms.values() for a, b in zip(ref, fn(*args)))
    assert err < 1e-9, err
    us = {k: [] for k in forms}
    for _ in range(reps):  # alternate the forms: a drifting machine affects both alike
        for name, fn in forms.items():
            fn(*args)
            t = time.perf_counter()
            for _ in range(calls):
                fn(*args)
            us[name].append((time.perf_counter() - t) / calls * 1e6)
    med = {k: statistics.median(v) for k, v in us.items()}
    print(f"batch {batch} ({hand.num_verts} vertices, 16 joints), max |difference| {err:.1e} mm:")
    for name, m in med.items():
        print(f"  {name:28s} {m:8.1f} us per call")
    base = med["joint by joint (baseline)"]
    print(f"  speed-up over the baseline: array form {base / med['array form, by tree level']:.2f}x, "
          f"compiled {base / med['compiled loop (lbs)']:.1f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--batch", default="1,32")
    args = ap.parse_args()
    for b in args.batch.split(","):
        bench(int(b), args.reps, args.calls)


if __name__ == "__main__":
    main()
