"""The GraFormers' self-attention as flash-attention kernels for GPUs, written in Pallas (Triton).

softmax(q k^T * scale) v with dropout on the probabilities, computed one (query block, key block)
tile at a time in on-chip memory: no (B, h, N, N) array ever reaches device memory. XLA's form
(graformer.attention_core) writes the scores, probabilities and dropout mask of every query block
out and reads them back, forward, recomputed forward and backward; at the paper config's stage 2
(batch 32, 4 heads, N = 3342 / 2562 nodes, bfloat16) its products' operands and results alone
are 144 GB per step for 4.5 TFLOP (31 FLOP per byte): 43 ms at an H100's bandwidth, against 17 ms
for the whole step's FLOPs at its peak, which caps stage 2 at ~28% MFU; with these kernels the
cap is ~68% (benchmarks/gpu_roofline.py).

The kernels follow FlashAttention-2: the forward keeps a running row maximum and sum (online
softmax) and stores each row's log-sum-exp; the backward recomputes each tile's probabilities
from it, one kernel for dK / dV (a key block per program, looping over the query blocks) and one
for dQ (a query block per program). The dropout mask is graformer.mask_bits' counter-based hash of
the element's index in the (B, h, N, N) array under the same two key words, drawn inside the
kernel: for one key these kernels drop exactly the probabilities the unblocked XLA form and the
CPU kernel (attention_ops) drop. N is padded to the block size (the padded keys masked out, the
padded query rows dropped); the head size must be a power of two >= 16 (Triton's dot). On several
devices the kernels run under shard_map over the batch (attention()).

Selected by graformer.attention_core with attention_impl 'pallas'. Off a GPU the kernels run in
Pallas' interpreter (slow, for tests; tests/models/test_attention_pallas.py checks values and
gradients against the XLA form there, and that the step lowers for CUDA to Triton calls with no
N^2 array). Not yet compiled or timed on a GPU: no device was lent to the sessions that wrote it;
benchmarks/gpu_run.sh checks it against the XLA form on the device before timing it. jax 0.11
deprecates Pallas' Triton backend in favour of Mosaic GPU (it still works there).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl

from sgf_jax.models import cpu_kernels, graformer


@dataclasses.dataclass(frozen=True)
class Tiles:
    """The kernels' tiling: query rows and key rows per tile (powers of two; N is padded to a
    multiple of the larger), and Triton's warps per program and software-pipeline stages. Not
    tuned on a GPU yet (benchmarks/attention.py --pallas-tiles sweeps them there)."""
    block_q: int = 64
    block_k: int = 64
    num_warps: int = 4
    num_stages: int = 2

    def __post_init__(self):
        for name in ("block_q", "block_k"):
            v = getattr(self, name)
            if v < 16 or v & (v - 1):
                raise ValueError(f"Tiles.{name} must be a power of two >= 16, got {v}")

    @classmethod
    def parse(cls, text: str) -> "Tiles":
        """'block_q,block_k[,num_warps[,num_stages]]', e.g. '128,64,8'."""
        return cls(*(int(x) for x in text.split(",")))

    def padded(self, n: int) -> int:
        m = max(self.block_q, self.block_k)
        return -(-n // m) * m


DEFAULT_TILES = Tiles()
_NEG = -0.7 * float(np.finfo(np.float32).max)  # masked-out score: exp() of it is 0, no inf - inf


def supported(q, dropout_threshold: int) -> str | None:
    """None when attention over q (B, h, N, c) can run on these kernels, else why not."""
    b, h, n, c = q.shape
    if c < 16 or c & (c - 1):
        return f"the head size {c} is not a power of two >= 16"
    if b % jax.device_count():
        return f"the batch {b} is not a multiple of the {jax.device_count()} devices it is split over"
    if dropout_threshold and b * h * n * n >= 1 << 32:
        return f"B h N^2 = {b * h * n * n} >= 2^32 (the dropout mask's counter is 32-bit)"
    if jnp.dtype(q.dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16)):
        return f"dtype {q.dtype}"
    try:
        importlib.import_module("jax.experimental.pallas.triton")  # deprecated in jax 0.11
    except ImportError as e:
        return f"this jax ({jax.__version__}) has no Pallas Triton backend ({e})"
    return None


def _params(tiles: Tiles):
    from jax.experimental.pallas import triton as plgpu
    return plgpu.CompilerParams(num_warps=tiles.num_warps, num_stages=tiles.num_stages)


def _keep(words_ref, bh, rows, cols, n: int, threshold: int):
    """Which probabilities of tile (rows, cols) of local head bh survive dropout: graformer.mask_bits'
    hash of the element index ((bh' * n + row) * n + col) under the two words (words_ref[0:2]),
    bh' = bh + words_ref[2], the shard's first head in the whole batch."""
    head = bh.astype(jnp.uint32) + words_ref[2]
    base = (head * jnp.uint32(n) + rows.astype(jnp.uint32)) * jnp.uint32(n)
    idx = base[:, None] + cols.astype(jnp.uint32)[None, :]
    return graformer.hash16(idx, words_ref[0], words_ref[1]) >= jnp.uint32(threshold)


def _scores(q, k, cols, n: int, scale: float):
    """(rows, cols) tile of q k^T * scale in float32, padded keys (cols >= n) masked out."""
    s = jax.lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32) * scale
    return jnp.where((cols < n)[None, :], s, _NEG)


def _dot(a, b, contract_a: int = 1, contract_b: int = 0):
    return jax.lax.dot_general(a, b, (((contract_a,), (contract_b,)), ((), ())),
                               preferred_element_type=jnp.float32)


def _forward_kernel(q_ref, k_ref, v_ref, words_ref, o_ref, lse_ref, *, n, scale, threshold,
                    keep_scale, bq, bk):
    bh, qi = pl.program_id(0), pl.program_id(1)
    rows = qi * bq + jnp.arange(bq)
    q = q_ref[...]
    c = q.shape[-1]

    def body(t, carry):
        acc, m, l = carry
        cols = t * bk + jnp.arange(bk)
        k = k_ref[pl.ds(t * bk, bk), :]
        v = v_ref[pl.ds(t * bk, bk), :]
        s = _scores(q, k, cols, n, scale)
        m_new = jnp.maximum(m, jnp.max(s, axis=1))
        alpha = jnp.exp(m - m_new)
        p = jnp.exp(s - m_new[:, None])
        l = alpha * l + jnp.sum(p, axis=1)
        if threshold:
            p = jnp.where(_keep(words_ref, bh, rows, cols, n, threshold), p * keep_scale, 0.0)
        acc = alpha[:, None] * acc + _dot(p.astype(v.dtype), v)
        return acc, m_new, l

    init = (jnp.zeros((bq, c), jnp.float32), jnp.full((bq,), _NEG, jnp.float32),
            jnp.zeros((bq,), jnp.float32))
    acc, m, l = jax.lax.fori_loop(0, pl.cdiv(n, bk), body, init)
    o_ref[...] = (acc / l[:, None]).astype(o_ref.dtype)
    lse_ref[...] = m + jnp.log(l)


def _tile_grads(q, k, v, do, lse, delta, words_ref, bh, rows, cols, n, scale, threshold, keep_scale):
    """The backward's per-tile quantities: (dropped probabilities, dS) of tile (rows, cols)."""
    p = jnp.exp(_scores(q, k, cols, n, scale) - lse[:, None])
    dp = _dot(do, v, 1, 1)  # dO V^T: the gradient of the dropped probabilities
    if threshold:
        keep = _keep(words_ref, bh, rows, cols, n, threshold)
        pd = jnp.where(keep, p * keep_scale, 0.0)
        dp = jnp.where(keep, dp * keep_scale, 0.0)
    else:
        pd = p
    ds = p * (dp - delta[:, None])
    return pd, ds


def _dkdv_kernel(q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, words_ref, dk_ref, dv_ref, *,
                 n, scale, threshold, keep_scale, bq, bk):
    bh, ki = pl.program_id(0), pl.program_id(1)
    cols = ki * bk + jnp.arange(bk)
    k = k_ref[...]
    v = v_ref[...]
    c = k.shape[-1]

    def body(t, carry):
        dk, dv = carry
        rows = t * bq + jnp.arange(bq)
        sl = pl.ds(t * bq, bq)
        q, do = q_ref[sl, :], do_ref[sl, :]
        pd, ds = _tile_grads(q, k, v, do, lse_ref[sl], delta_ref[sl], words_ref, bh, rows, cols,
                             n, scale, threshold, keep_scale)
        dv = dv + _dot(pd.astype(do.dtype), do, 0, 0)  # P_d^T dO
        dk = dk + _dot(ds.astype(q.dtype), q, 0, 0)    # dS^T Q
        return dk, dv

    zero = jnp.zeros((bk, c), jnp.float32)
    dk, dv = jax.lax.fori_loop(0, pl.cdiv(n, bq), body, (zero, zero))
    dk_ref[...] = (dk * scale).astype(dk_ref.dtype)
    dv_ref[...] = dv.astype(dv_ref.dtype)


def _dq_kernel(q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, words_ref, dq_ref, *,
               n, scale, threshold, keep_scale, bq, bk):
    bh, qi = pl.program_id(0), pl.program_id(1)
    rows = qi * bq + jnp.arange(bq)
    q, do, lse, delta = q_ref[...], do_ref[...], lse_ref[...], delta_ref[...]

    def body(t, dq):
        cols = t * bk + jnp.arange(bk)
        sl = pl.ds(t * bk, bk)
        k, v = k_ref[sl, :], v_ref[sl, :]
        _, ds = _tile_grads(q, k, v, do, lse, delta, words_ref, bh, rows, cols, n, scale,
                            threshold, keep_scale)
        return dq + _dot(ds.astype(k.dtype), k)

    dq = jax.lax.fori_loop(0, pl.cdiv(n, bk), body, jnp.zeros(q.shape, jnp.float32))
    dq_ref[...] = (dq * scale).astype(dq_ref.dtype)


def _specs(np_: int, c: int, rows: int):
    """BlockSpecs over (BH, Np, c) / (BH, Np) arrays for a grid (BH, Np / rows): a tile of `rows`
    rows, the whole sequence, the same for per-row statistics, and the 4 mask words."""
    tile = pl.BlockSpec((None, rows, c), lambda b, i: (b, i, 0))
    whole = pl.BlockSpec((None, np_, c), lambda b, i: (b, 0, 0))
    row_tile = pl.BlockSpec((None, rows), lambda b, i: (b, i))
    row_whole = pl.BlockSpec((None, np_), lambda b, i: (b, 0))
    words = pl.BlockSpec((4,), lambda b, i: (0,))  # the two key words, the first head, 0
    return tile, whole, row_tile, row_whole, words


def _call(kernel, grid, in_specs, out_specs, out_shape, interpret, tiles, name):
    kw = {} if interpret else {"compiler_params": _params(tiles)}
    return pl.pallas_call(kernel, grid=grid, in_specs=in_specs, out_specs=out_specs,
                          out_shape=out_shape, interpret=interpret, name=name, **kw)


def _kernel(fn, n, scale, threshold, keep_scale, tiles):
    return functools.partial(fn, n=n, scale=scale, threshold=threshold, keep_scale=keep_scale,
                             bq=tiles.block_q, bk=tiles.block_k)


def _forward(q, k, v, words, n, scale, threshold, keep_scale, interpret, tiles):
    bh, np_, c = q.shape
    tile, whole, row_tile, _, wspec = _specs(np_, c, tiles.block_q)
    return _call(_kernel(_forward_kernel, n, scale, threshold, keep_scale, tiles),
                 (bh, np_ // tiles.block_q), [tile, whole, whole, wspec], [tile, row_tile],
                 [jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((bh, np_), jnp.float32)],
                 interpret, tiles, "sgf_attention_fwd")(q, k, v, words)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6, 7, 8, 9))
def _flash(q, k, v, words, n, scale, threshold, keep_scale, interpret, tiles):
    return _forward(q, k, v, words, n, scale, threshold, keep_scale, interpret, tiles)[0]


def _flash_fwd(q, k, v, words, n, scale, threshold, keep_scale, interpret, tiles):
    o, lse = _forward(q, k, v, words, n, scale, threshold, keep_scale, interpret, tiles)
    return o, (q, k, v, words, o, lse)


def _flash_bwd(n, scale, threshold, keep_scale, interpret, tiles, res, do):
    q, k, v, words, o, lse = res
    bh, np_, c = q.shape
    do = do.astype(q.dtype)
    delta = jnp.sum(o.astype(jnp.float32) * do.astype(jnp.float32), axis=-1)  # rowsum(dO * O)
    k_tile, whole, _, row_whole, wspec = _specs(np_, c, tiles.block_k)  # a key block per program
    dk, dv = _call(_kernel(_dkdv_kernel, n, scale, threshold, keep_scale, tiles),
                   (bh, np_ // tiles.block_k),
                   [whole, k_tile, k_tile, whole, row_whole, row_whole, wspec], [k_tile, k_tile],
                   [jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
                   interpret, tiles, "sgf_attention_dkdv")(q, k, v, do, lse, delta, words)
    q_tile, whole, row_tile, _, wspec = _specs(np_, c, tiles.block_q)  # a query block per program
    dq = _call(_kernel(_dq_kernel, n, scale, threshold, keep_scale, tiles), (bh, np_ // tiles.block_q),
               [q_tile, whole, whole, q_tile, row_tile, row_tile, wspec], q_tile,
               jax.ShapeDtypeStruct(q.shape, q.dtype), interpret, tiles, "sgf_attention_dq")(
        q, k, v, do, lse, delta, words)
    return dq, dk, dv, None


_flash.defvjp(_flash_fwd, _flash_bwd)


def _local(q, k, v, words, *, n, scale, threshold, keep_scale, interpret, tiles, first_head):
    """The kernels on this device's (b, h, n, c) q / k / v; first_head: of the whole batch's B h."""
    b, h, _, c = q.shape
    np_ = tiles.padded(n)
    pad = ((0, 0), (0, np_ - n), (0, 0))
    q3, k3, v3 = (jnp.pad(x.reshape(b * h, n, c), pad) for x in (q, k, v))
    info = jnp.concatenate([words.astype(jnp.uint32),
                            jnp.asarray(first_head, jnp.uint32).reshape(1), jnp.zeros((1,), jnp.uint32)])
    o = _flash(q3, k3, v3, info, n, scale, threshold, keep_scale, interpret, tiles)
    return o[:, :n].reshape(b, h, n, c)


def attention(q, k, v, *, scale: float, words=None, threshold: int = 0, keep_scale: float = 1.0,
              interpret: bool | None = None, tiles: Tiles | None = None):
    """softmax(q k^T * scale) v, q / k / v (B, h, N, c), with dropout where threshold > 0 (words:
    graformer.mask_words(key), keep where the 16-bit hash >= threshold, kept scaled by keep_scale).
    interpret: run Pallas' interpreter (default: off a GPU, i.e. unless
    cpu_kernels.trace_platform() is 'gpu'). tiles: the kernels' tiling (default DEFAULT_TILES).

    On several devices the kernels run under shard_map over a ('data',) mesh of all of them, the
    batch split as the training step shards it (training.sharding), each shard offsetting its
    heads' mask index, so the mask is the one device's; B must be a multiple of the device count."""
    why = supported(q, threshold)
    if why:
        raise ValueError(f"attention_pallas: {why}")
    if interpret is None:
        interpret = cpu_kernels.trace_platform() != "gpu"
    b, h, n, c = q.shape
    words = jnp.zeros((2,), jnp.uint32) if words is None else words
    attrs = dict(n=n, scale=float(scale), threshold=int(threshold), keep_scale=float(keep_scale),
                 interpret=bool(interpret), tiles=tiles or DEFAULT_TILES)
    devices = jax.device_count()
    if devices == 1:
        return _local(q, k, v, words, first_head=0, **attrs)
    from jax.sharding import PartitionSpec as P
    mesh = jax.make_mesh((devices,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))

    def shard(q, k, v, words):
        return _local(q, k, v, words, first_head=jax.lax.axis_index("data") * (q.shape[0] * h), **attrs)
    return jax.shard_map(shard, mesh=mesh, in_specs=(P("data"),) * 3 + (P(),), out_specs=P("data"),
                         check_vma=False)(q, k, v, words)
