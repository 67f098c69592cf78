"""The GraFormers' self-attention, softmax(q k^T * scale) v with dropout on the probabilities, as
one fused C++ kernel per direction on XLA:CPU (cpu_conv3d.cc, through the XLA FFI).

XLA's form (graformer.attention_core) writes the (B, h, N, N) scores, probabilities and dropout
mask to memory and reads them back several times, forward and backward; at the tiny config's
refinement graph (N = 942, batch 4, 4 heads) those are 57 MB each, and that traffic and the
narrow (c = 16) products took about a third of the shape stage's train step. The kernel keeps one
block of query rows' scores in cache at a time (memory O(threads x rows x N), no N^2 array) and
recomputes them in the backward from per-row statistics (max, sum of exp), as flash attention
does. Its dropout mask is graformer.mask_bits' hash of the element index under the same two
words, so for one key it drops exactly the elements the XLA form drops; values and gradients agree
with it to float32 rounding (tests/models/test_attention_ops.py; timings:
benchmarks/attention.py).

Used by graformer.attention_core where `form` picks it (attention_impl 'auto' or 'cpu_kernel'):
float32 on one CPU device outside conv3d.portable(), the library built (cpu_kernels.usable), and
for dropout a mask counter that fits 32 bits (B h N^2 < 2^32, as mask_bits requires).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.models import cpu_kernels


def form(impl: str, q, dropout_threshold: int) -> str:
    """'cpu_kernel', 'pallas' or 'xla': which form attention over q (B, h, N, c) runs in now, for
    GraFormerConfig.attention_impl `impl`. 'auto' takes the CPU kernel where it may run, else XLA's
    form; 'cpu_kernel' and 'pallas' (the GPU flash-attention kernels, attention_pallas) insist (a
    ValueError where they can't, saying why), except inside conv3d.portable() (exports), where every
    impl traces the XLA form, the same function."""
    if impl == "xla" or cpu_kernels.in_portable() or q.size == 0:
        return "xla"
    if impl == "pallas":
        from sgf_jax.models import attention_pallas
        why = attention_pallas.supported(q, dropout_threshold)
        if why:
            raise ValueError(f"attention impl 'pallas' can't run here: {why}; use 'auto' or 'xla'")
        return "pallas"
    b, h, n, _ = q.shape
    fits = dropout_threshold == 0 or b * h * n * n < 1 << 32
    if cpu_kernels.usable(q.dtype) and fits:
        return "cpu_kernel"
    if impl == "cpu_kernel":
        raise ValueError(
            "attention impl 'cpu_kernel' needs float32 on a single CPU device and the built C++ kernels"
            + ("" if fits else ", and with dropout B h N^2 < 2^32") + f" (got dtype {q.dtype}, "
            f"{jax.device_count()} {jax.default_backend()} device(s), kernels "
            f"{'built' if cpu_kernels.load() is not None else 'unavailable'}, (B, h, N, c) = {q.shape}); "
            "use 'auto' or 'xla'")
    return "xla"


def _attrs(scale: float, threshold: int, keep_scale: float) -> dict:
    return {"keep_scale": np.float32(keep_scale), "scale": np.float32(scale), "threshold": np.int64(threshold)}


def _forward(q, k, v, words, scale, threshold, keep_scale):
    shape = jax.ShapeDtypeStruct(q.shape, jnp.float32)
    stats = jax.ShapeDtypeStruct(q.shape[:-1] + (2,), jnp.float32)
    return jax.ffi.ffi_call(cpu_kernels.ATTENTION_TARGET, (shape, stats), vmap_method="sequential")(
        q, k, v, words, **_attrs(scale, threshold, keep_scale))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6))
def _attention(q, k, v, words, scale, threshold, keep_scale):
    return _forward(q, k, v, words, scale, threshold, keep_scale)[0]


def _attention_fwd(q, k, v, words, scale, threshold, keep_scale):
    o, stats = _forward(q, k, v, words, scale, threshold, keep_scale)
    return o, (q, k, v, words, o, stats)


def _attention_bwd(scale, threshold, keep_scale, res, g):
    q, k, v, words, o, stats = res
    shape = jax.ShapeDtypeStruct(q.shape, jnp.float32)
    dq, dk, dv = jax.ffi.ffi_call(cpu_kernels.ATTENTION_BWD_TARGET, (shape, shape, shape),
                                  vmap_method="sequential")(
        q, k, v, o, g.astype(jnp.float32), stats, words, **_attrs(scale, threshold, keep_scale))
    return dq, dk, dv, None


_attention.defvjp(_attention_fwd, _attention_bwd)


def attention(q, k, v, *, scale: float, words=None, threshold: int = 0, keep_scale: float = 1.0):
    """softmax(q k^T * scale) v per head, q, k, v (B, h, N, c) float32 -> (B, h, N, c), on the
    fused kernel. Dropout (threshold > 0): element (b, h, i, j) of the probabilities is kept where
    the 16-bit hash of its index under `words` ((2,) uint32, graformer.mask_words) is >= threshold,
    and scaled by keep_scale; threshold 0 is no dropout (words unused)."""
    if q.ndim != 4 or k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"attention: q, k, v must be (B, h, N, c) of one shape, got {q.shape}, {k.shape}, {v.shape}")
    if not 0 <= threshold <= 1 << 16:
        raise ValueError(f"attention: threshold must be in [0, 65536], got {threshold}")
    words = jnp.zeros((2,), jnp.uint32) if words is None else jnp.asarray(words, jnp.uint32)
    return _attention(q, k, v, words, float(scale), int(threshold), float(keep_scale))
