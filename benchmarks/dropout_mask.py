"""Dropout masks: jax.random.bits (threefry2x32, rbg, unsafe_rbg) and flax's nn.Dropout vs the
GraFormers' counter-based mask_bits (sgf_jax/models/graformer.py), each with the dropout it feeds.

    python benchmarks/dropout_mask.py
    python benchmarks/dropout_mask.py --shapes 4x4x942x942 --reps 9

One jitted call per repetition: 16 random bits per element of the array (a (B, heads, rows, N)
attention-probability array, or a (B, N, F) activation: the last two default shapes), the keep
mask at rate 0.1 and the rescaled values, as graformer._dropout computes them; and flax's
nn.Dropout of the same array (jax.random.bernoulli: 32 bits per element to a uniform float),
what the GraFormers' activation dropouts ran until session 12. Prints the median milliseconds per
call and mask_bits' speed-up over each under the same PRNG implementation, all measured in this run.
"""
from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from _timing import median_ms
from sgf_jax.models.graformer import DROPOUT_BITS, mask_bits

# the tiny config's refinement and hand GraFormers (batch 4, 4 heads, unblocked), one query
# block of 1024 rows of a 3340-node graph at batch 1, and the activations (B, N, hidden) of the
# tiny refinement GraFormer and of the paper config's hand-object graph at batch 8
SHAPES = "4x4x942x942,4x4x780x780,1x4x1024x3340,4x942x64,8x3340x128"
IMPLS = ("threefry2x32", "rbg", "unsafe_rbg")


def _dropout(bits_fn, rate: float = 0.1):
    threshold = int(round(rate * (1 << DROPOUT_BITS)))
    scale = np.float32((1 << DROPOUT_BITS) / ((1 << DROPOUT_BITS) - threshold))

    def f(probs, key):
        keep = bits_fn(key, probs.shape) >= threshold
        return jnp.where(keep, probs * scale, 0.0)

    return jax.jit(f)


def _flax_dropout(rate: float = 0.1):
    import flax.linen as nn

    def f(x, key):
        return nn.Dropout(rate).apply({}, x, deterministic=False, rngs={"dropout": key})

    return jax.jit(f)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shapes", default=SHAPES)
    p.add_argument("--reps", type=int, default=7)
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} backend {jax.default_backend()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    forms = {"jax.random.bits": lambda k, s: jax.random.bits(k, s, jnp.uint16), "mask_bits": mask_bits}
    for spec in args.shapes.split(","):
        shape = tuple(int(n) for n in spec.split("x"))
        probs = jnp.full(shape, 1e-3, jnp.float32)
        for impl in IMPLS:
            key = jax.random.key(0, impl=impl)
            ms = {name: median_ms(_dropout(fn), (probs, key), args.reps) for name, fn in forms.items()}
            ms["nn.Dropout"] = median_ms(_flax_dropout(), (probs, key), args.reps)
            print(f"{spec:16s} {impl:12s} " + "  ".join(f"{n} {v:7.2f} ms" for n, v in ms.items())
                  + f"  mask_bits {ms['jax.random.bits'] / ms['mask_bits']:5.2f}x / "
                  + f"{ms['nn.Dropout'] / ms['mask_bits']:5.2f}x faster"
                  + f"  [load {os.getloadavg()[0]:.1f}]", flush=True)


if __name__ == "__main__":
    main()
