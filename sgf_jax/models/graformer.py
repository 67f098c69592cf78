"""GraFormer (Zhao et al., CVPR 2022) over a static mesh graph, as SPEC 4 describes it.

    x (B, N, Cin) -> ChebConv(Cin -> d) -> num_layers x [GraAttention, ResChebGC] -> ChebConv(d -> Cout)

The graph is any MeshGraph-like object: `senders`, `receivers` (E,) int32, `weights` (E,) float32
entries of A_hat = D^-1/2 (A + I) D^-1/2, and `num_nodes`. The Laplacian L = I - A_hat is applied
by sparse propagation (graph_ops.propagate), never as a dense N x N matrix.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.models import attention_ops, graph_ops
from sgf_jax.models.common import compute_dtype, torch_cheb_xavier_normal

ADJACENCIES = ("identity", "learned")

dense_init = nn.initializers.xavier_uniform()
ATTENTION_IMPLS = ("auto", "xla", "cpu_kernel", "pallas")  # GraFormerConfig.attention_impl


@dataclasses.dataclass(frozen=True)
class GraFormerConfig:
    """Settings of one GraFormer (defaults: the paper's d=128, 5 layers, 4 heads, K=2).

    in_features / out_features: per-node input / output sizes (1715 / 3 in the paper).
    dropout: after each attention / GraphNet sub-layer (0.25 in the reference training scripts).
    attn_dropout: on the attention probabilities; gconv_dropout: inside ResChebGC.
    graphnet_adjacency: 'identity' (GraphNet is a plain FFN) or 'learned' (a weight per mesh edge,
      initialised to the identity, normalised D^-1/2 |W| D^-1/2 like the official LAM_Gconv).
    use_gcn: False turns every ChebConv into a per-node Linear (the paper's "w/o GCN").
    use_transformer: False drops the GraAttention blocks (the paper's "w/o Transformer").
    graph_impl: graph_ops form ('auto', 'cpu_kernel', 'gather', 'segment_sum', 'sorted_segment',
      'dense'); 'auto' runs ChebConv on the C++ kernel where it can (graph_ops.chebyshev_layer).
    attention_block: graphs with more nodes than this run attention in blocks of this many query
      rows, each block's scores recomputed in the backward pass (attention_core): memory
      O(B h block N) instead of O(B h N^2), for one more attention forward of compute. 0: never.
      (XLA's form only: the fused kernel never holds N^2 values.)
    attention_impl: 'auto' (the fused C++ kernel where it can run: float32 on one CPU device;
      attention_ops), 'cpu_kernel' (the kernel or an error), 'pallas' (flash-attention kernels for
      GPUs, attention_pallas; not yet run on a GPU, so not what 'auto' picks there), or 'xla'
      (attention_core's XLA form).
    """
    in_features: int = 1715
    out_features: int = 3
    hidden: int = 128
    num_layers: int = 5
    num_heads: int = 4
    cheb_k: int = 2
    dropout: float = 0.25
    attn_dropout: float = 0.1
    gconv_dropout: float = 0.1
    graphnet_adjacency: str = "identity"
    use_gcn: bool = True
    use_transformer: bool = True
    graph_impl: str = "auto"
    attention_block: int = 1024
    attention_impl: str = "auto"
    dtype: str = "float32"

    def __post_init__(self):
        if self.graphnet_adjacency not in ADJACENCIES:
            raise ValueError(f"GraFormerConfig.graphnet_adjacency must be one of {ADJACENCIES}, "
                             f"got {self.graphnet_adjacency!r}")
        if self.hidden % self.num_heads:
            raise ValueError(f"GraFormerConfig.hidden={self.hidden} must be divisible by "
                             f"num_heads={self.num_heads}")
        if self.attention_block < 0:
            raise ValueError(f"GraFormerConfig.attention_block must be >= 0, got {self.attention_block}")
        if self.graph_impl not in ("auto",) + graph_ops.CHEB_IMPLS:
            raise ValueError(f"GraFormerConfig.graph_impl must be one of {('auto',) + graph_ops.CHEB_IMPLS}, "
                             f"got {self.graph_impl!r}")
        if self.attention_impl not in ATTENTION_IMPLS:
            raise ValueError(f"GraFormerConfig.attention_impl must be one of {ATTENTION_IMPLS}, "
                             f"got {self.attention_impl!r}")
        if self.cheb_k < 0:
            raise ValueError(f"GraFormerConfig.cheb_k must be >= 0, got {self.cheb_k}")
        compute_dtype(self.dtype)


@dataclasses.dataclass(frozen=True)
class NodeSum:
    """Node features (B, N, F) given as a sum of factors that are cheap to project:

        x[b, n] = shared[b, p(n)] + node[n] + coords[b, n] @ coords_kernel + coords_bias

    where the nodes are `counts[0]` nodes of shared row 0, then `counts[1]` of row 1, ...
    (ShapeGraFormer: one vector per part shared by all its nodes, plus a positional embedding of
    the template, or of the first-stage vertices through a Dense). A linear map of x then costs
    B * P + N rows (and an (r, F) kernel) instead of B * N rows of F features: the GraFormers'
    input ChebConv (F = 1715 -> 3 x 128 at the paper size) is applied factor by factor, and the
    (B, N, F) array is never built (`dense()` builds it, for the other layers that need it).
    """

    shared: Any                  # (B, P, F)
    counts: tuple[int, ...]      # P node counts (static)
    node: Any = None             # (N, F), the same for every example
    coords: Any = None           # (B, N, r)
    coords_kernel: Any = None    # (r, F)
    coords_bias: Any = None      # (F,)

    def __post_init__(self):
        if self.shared.ndim != 3 or self.shared.shape[1] != len(self.counts):
            raise ValueError(f"NodeSum: shared must be (B, {len(self.counts)}, F), got {self.shared.shape}")
        if (self.coords is None) != (self.coords_kernel is None):
            raise ValueError("NodeSum: coords and coords_kernel go together")

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.shared.shape[0], int(sum(self.counts)), self.shared.shape[-1])

    @property
    def ndim(self) -> int:
        return 3

    def _per_node(self, rows):
        """(B, P, M) per-part rows -> (B, N, M): each row repeated over its part's nodes."""
        b, _, m = rows.shape
        return jnp.concatenate([jnp.broadcast_to(rows[:, p:p + 1], (b, c, m))
                                for p, c in enumerate(self.counts)], axis=1)

    def project(self, w, dtype=None):
        """x @ w for w (F, M) -> (B, N, M), in ``dtype`` (default: w's)."""
        dt = dtype or w.dtype
        w = w.astype(dt)
        y = self._per_node(self.shared.astype(dt) @ w)  # (B, N, M) from (B, P, M)
        if self.node is not None:
            y = y + (self.node.astype(dt) @ w)[None]
        if self.coords is not None:
            y = y + self.coords.astype(dt) @ (self.coords_kernel.astype(dt) @ w)
            if self.coords_bias is not None:
                y = y + self.coords_bias.astype(dt) @ w
        return y

    def dense(self, dtype=None):
        """The (B, N, F) features, in ``dtype`` (default: the factors' common type)."""
        dt = dtype or jnp.result_type(*(a for a in (self.shared, self.node, self.coords) if a is not None))
        x = self._per_node(self.shared.astype(dt))
        if self.node is not None:
            x = x + self.node.astype(dt)[None]
        if self.coords is not None:
            x = x + (self.coords.astype(dt) @ self.coords_kernel.astype(dt))
            if self.coords_bias is not None:
                x = x + self.coords_bias.astype(dt)
        return x


def as_array(x, dtype=None):
    """x itself, or a NodeSum's (B, N, F) features."""
    if isinstance(x, NodeSum):
        return x.dense(dtype)
    return x if dtype is None else x.astype(dtype)


def _edges(graph):
    """(EdgeTables, weights (E,) float32 numpy) of a MeshGraph-like object."""
    w = np.asarray(graph.weights, np.float32)
    return graph_ops.tables_of(graph), w


class ChebConv(nn.Module):
    """out = sum_{k=0..K} T_k(L) X W_k + b with L = I - A_hat;  (B, N, Cin) -> (B, N, Cout).

    T0 = I, T1 = L, T_k = 2 L T_{k-1} - T_{k-2}; graph_ops.chebyshev_layer: when Cin > Cout the
    projections X W_k come first and the sum is evaluated by Clenshaw's recurrence on Cout features
    (a NodeSum input is projected factor by factor, then summed by graph_ops.chebyshev_sum);
    otherwise the basis T_k X is built on Cin features and projected in one matmul. Both use K
    propagations; on one CPU device in float32 the layer is one C++ kernel call.
    Params: 'kernel' (K+1, Cin, Cout) (official GraFormer Xavier-normal), 'bias' (Cout,).
    """
    features: int
    graph: Any
    k: int = 2
    impl: str = "auto"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        kernel = self.param("kernel", torch_cheb_xavier_normal, (self.k + 1, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        tables, w = _edges(self.graph)
        kernel = kernel.astype(self.dtype)
        if isinstance(x, NodeSum) and cin > self.features:  # projected factor by factor, then summed
            wcat = kernel.transpose(1, 0, 2).reshape(cin, (self.k + 1) * self.features)
            y = x.project(wcat, self.dtype)  # (B, N, (K+1) Cout) = [X W_0, ..., X W_K]
            return graph_ops.chebyshev_sum(y, w, tables, self.k, self.impl) + bias.astype(self.dtype)
        return graph_ops.chebyshev_layer(as_array(x, self.dtype), kernel, bias.astype(self.dtype), w, tables,
                                         self.k, self.impl)


class NodeLinear(nn.Module):
    """Per-node Linear standing in for a ChebConv when use_gcn is off;  (B, N, Cin) -> (B, N, Cout)."""
    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.features, kernel_init=dense_init, dtype=self.dtype)(as_array(x))


class LayerNorm(nn.Module):
    """The official GraFormer LayerNorm: gamma (x - mean) / (std + eps) + beta, unbiased std."""
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        f = x.shape[-1]
        gamma = self.param("scale", nn.initializers.ones, (f,))
        beta = self.param("bias", nn.initializers.zeros, (f,))
        x32 = x.astype(jnp.float32)
        mean = x32.mean(-1, keepdims=True)
        std = jnp.sqrt(jnp.sum((x32 - mean) ** 2, -1, keepdims=True) / max(f - 1, 1))
        return (gamma * (x32 - mean) / (std + self.eps) + beta).astype(x.dtype)


DROPOUT_BITS = 16  # attention-dropout masks compare 16-bit random integers (rate exact to 2^-16)


def _fmix32(x):
    """MurmurHash3's 32-bit finaliser: a bijection of uint32 whose every output bit depends on
    every input bit (avalanche)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def hash16(index, w0, w1):
    """mask_bits' 16 random bits (in uint32) for element `index` (uint32) under key words w0, w1:
    two rounds of _fmix32, keyed before each. The Pallas attention kernels draw their dropout
    masks with it too (attention_pallas)."""
    x = _fmix32(index * jnp.uint32(0x9E3779B9) + w0)
    return _fmix32(x ^ w1) >> 16


def mask_words(key) -> jax.Array:
    """The two uint32 words mask_bits keys its hash with (the fused attention kernel takes them)."""
    return jax.random.bits(key, (2,), jnp.uint32)


def dropout_threshold(rate: float) -> tuple[int, float]:
    """(threshold, scale) of inverted dropout at `rate` on 16-bit hashes: keep where bits >=
    threshold (probability 1 - rate, exact to 2^-16), scale the kept by 1 / that probability."""
    threshold = int(round(rate * (1 << DROPOUT_BITS)))
    return threshold, (1 << DROPOUT_BITS) / ((1 << DROPOUT_BITS) - threshold)


def mask_bits(key, shape) -> jax.Array:
    """uint16 random bits of `shape` for dropout masks: a counter-based hash of the element's index
    under two 32-bit words drawn from `key` (two rounds of _fmix32, keyed before each). Elementwise
    integer arithmetic that XLA fuses into the consumer: on XLA:CPU jax.random.bits ran the
    (4, 4, 942, 942) mask of the tiny config's refinement GraFormer in 240 ms (threefry, rbg and
    unsafe_rbg alike: ~17 ns per element), this in 30-40 ms with the dropout itself
    (benchmarks/README.md, "attention-dropout masks"). A statistical generator, not a
    cryptographic one: the same bits for the same key and shape, wherever they are drawn."""
    n = int(np.prod(shape))
    if n >= 1 << 32:
        raise ValueError(f"mask_bits: {n} elements, the counter is 32-bit (split the mask into blocks)")
    words = mask_words(key)
    return hash16(jax.lax.iota(jnp.uint32, n).reshape(shape), words[0], words[1]).astype(jnp.uint16)


def _dropout(x, rate: float, key):
    """Inverted dropout from 16-bit random integers (mask_bits: the same mask for the same key
    wherever it is redrawn, e.g. in a blocked attention's backward): each element kept with
    probability 1 - rate (exact to 2^-16) and scaled by the inverse of that probability."""
    threshold, scale = dropout_threshold(rate)
    if threshold == 0:
        return x
    keep = mask_bits(key, x.shape) >= threshold
    return jnp.where(keep, x * jnp.asarray(scale, x.dtype), jnp.zeros((), x.dtype))


class Dropout(nn.Module):
    """nn.Dropout's inverted dropout (rng stream 'dropout', identity when deterministic) on
    mask_bits: on XLA:CPU flax's jax.random.bernoulli spent ~12 ns per element (2.9 ms for the
    tiny refinement GraFormer's (4, 942, 64) activations, 38 ms at the paper graph's
    (8, 3340, 128)) where these bits cost ~1 ns (benchmarks/dropout_mask.py)."""
    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        if deterministic or self.rate <= 0.0:
            return x
        return _dropout(x, self.rate, self.make_rng("dropout"))


def attention_core(q, k, v, *, dropout: float = 0.0, key=None, block: int = 0, impl: str = "auto"):
    """softmax(q k^T / sqrt(c)) v per head, with dropout on the probabilities;  q, k, v (B, h, N, c).

    impl 'auto' runs the fused C++ kernel where it can (float32 on one CPU device;
    attention_ops.form), 'cpu_kernel' there only (an error elsewhere, but XLA's form inside
    conv3d.portable()): the same function, and for one key the same dropout mask as the unblocked
    XLA form below, computed in cache with no N^2 array (`block` does not apply to it).
    impl 'pallas': the flash-attention kernels for GPUs (attention_pallas; a head size that is a
    power of two >= 16, a batch the devices divide; interpreted off a GPU), the same function and
    dropout mask.
    impl 'xla', or 'auto' where the kernel can't run:

    The scores are softmaxed in float32 and used in q's dtype. With block > 0 and N > block, the
    query rows go in ceil(N / block) equal blocks (rows rounded up to a multiple of 8, the last
    block zero-padded) through lax.map, each block under jax.checkpoint: its (B, h, rows, N)
    scores, probabilities and dropout mask exist only while the block is computed, forward and
    again in the backward, never all N^2 at once. Block i's mask is drawn from fold_in(key, i)
    (unblocked: from key), so it is redrawn identically in the backward. Values and gradients
    equal the unblocked computation's (without dropout; tests/models/test_graformer.py).
    dropout > 0 needs `key`; dropout = 0 is the deterministic (eval) computation.
    """
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"attention_core: impl must be one of {ATTENTION_IMPLS}, got {impl!r}")
    b, h, n, c = q.shape
    scale = np.float32(1.0 / np.sqrt(c))
    if dropout > 0 and key is None:
        raise ValueError("attention_core: dropout > 0 needs a PRNG key")
    threshold, keep_scale = dropout_threshold(dropout) if dropout > 0 else (0, 1.0)
    chosen = attention_ops.form(impl, q, threshold)
    if chosen == "cpu_kernel":
        words = mask_words(key) if threshold else None
        return attention_ops.attention(q, k, v, scale=scale, words=words, threshold=threshold,
                                       keep_scale=keep_scale).astype(q.dtype)
    if chosen == "pallas":
        from sgf_jax.models import attention_pallas  # imports Pallas: only when chosen
        words = mask_words(key) if threshold else None
        return attention_pallas.attention(q, k, v, scale=scale, words=words, threshold=threshold,
                                          keep_scale=keep_scale)

    def rows(qb, kb=None):
        logits = jnp.einsum("bhqc,bhkc->bhqk", qb, k).astype(jnp.float32) * scale
        probs = jax.nn.softmax(logits, axis=-1).astype(q.dtype)
        if dropout > 0:
            probs = _dropout(probs, dropout, kb)
        return jnp.einsum("bhqk,bhkc->bhqc", probs, v)

    if block <= 0 or n <= block:
        return rows(q, key)
    nb = -(-n // block)
    block = -(-n // nb)  # the fewest blocks of at most `block` rows, as even as possible
    block += -block % 8
    qp = jnp.pad(q, ((0, 0), (0, 0), (0, nb * block - n), (0, 0)))
    qp = qp.reshape(b, h, nb, block, c).transpose(2, 0, 1, 3, 4)  # (nb, B, h, block, c)
    xs = (qp,) if dropout == 0 else (qp, jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(nb)))
    out = jax.lax.map(lambda a: jax.checkpoint(rows, prevent_cse=False)(*a), xs)
    return out.transpose(1, 2, 0, 3, 4).reshape(b, h, nb * block, c)[:, :, :n]


class MultiHeadAttention(nn.Module):
    """Full self-attention over the nodes: Q/K/V/out Linear with bias;  (B, N, d) -> (B, N, d).

    The attention itself is attention_core (blocked over query rows when N > block)."""
    num_heads: int
    attn_dropout: float = 0.1
    dtype: Any = jnp.float32
    block: int = 0
    impl: str = "auto"

    @nn.compact
    def __call__(self, x, deterministic: bool):
        b, n, d = x.shape
        h = self.num_heads
        dense = lambda name: nn.Dense(d, kernel_init=dense_init, dtype=self.dtype, name=name)
        # heads-major (B, h, N, c): both attention matmuls are plain batched GEMMs (on XLA:CPU 2.3x
        # faster fwd+bwd at N = 3340 than contracting a (B, N, h, c) layout in place:
        # benchmarks/attention.py)
        q, k, v = (dense(nm)(x).reshape(b, n, h, d // h).transpose(0, 2, 1, 3)
                   for nm in ("query", "key", "value"))
        rate = 0.0 if deterministic else float(self.attn_dropout)
        key = self.make_rng("dropout") if rate > 0 else None
        out = attention_core(q, k, v, dropout=rate, key=key, block=self.block, impl=self.impl)
        return dense("out")(out.transpose(0, 2, 1, 3).reshape(b, n, d))


class GraphNet(nn.Module):
    """GraFormer's GraphNet (the FFN slot): Linear(d->2d)(A x), ReLU, Linear(2d->d)(A h).

    adjacency 'identity': A = I (a plain FFN). 'learned': A has one learned weight per graph edge
    ('adjacency', (E,), init 1 on self-loops and 0 elsewhere = identity), normalised
    D^-1/2 |W| D^-1/2 style: w_e / sqrt(d_r d_s), d_i = sum_{e into i} |w_e| + 1e-5.
    """
    graph: Any
    adjacency: str = "identity"
    impl: str = "auto"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        if self.adjacency == "identity":
            mix = lambda v: v
        else:
            tables = graph_ops.tables_of(self.graph)
            snd, rcv = tables.senders, tables.receivers
            a = self.param("adjacency", lambda key, s: jnp.asarray((snd == rcv).astype(np.float32)),
                           snd.shape)
            deg = jax.ops.segment_sum(jnp.abs(a), rcv, num_segments=tables.num_nodes) + 1e-5
            inv = jax.lax.rsqrt(deg)
            a_norm = a * inv[rcv] * inv[snd]
            mix = lambda v: graph_ops.propagate(v, a_norm, tables, self.impl)
        h = nn.relu(nn.Dense(2 * d, kernel_init=dense_init, dtype=self.dtype, name="fc1")(mix(x)))
        return nn.Dense(d, kernel_init=dense_init, dtype=self.dtype, name="fc2")(mix(h))


class GraAttention(nn.Module):
    """Pre-LN block: x += Drop(MHA(LN x)); x += Drop(GraphNet(LN x));  (B, N, d) -> (B, N, d)."""
    cfg: GraFormerConfig
    graph: Any

    @nn.compact
    def __call__(self, x, deterministic: bool):
        cfg, dt = self.cfg, compute_dtype(self.cfg.dtype)
        h = MultiHeadAttention(cfg.num_heads, cfg.attn_dropout, dt, cfg.attention_block, cfg.attention_impl,
                               name="attention")(
            LayerNorm(name="norm1")(x), deterministic)
        x = x + Dropout(cfg.dropout)(h, deterministic)
        h = GraphNet(self.graph, cfg.graphnet_adjacency, cfg.graph_impl, dt, name="graphnet")(
            LayerNorm(name="norm2")(x))
        return x + Dropout(cfg.dropout)(h, deterministic)


def graph_conv(cfg: GraFormerConfig, graph, features: int, name: str) -> nn.Module:
    """A ChebConv, or a per-node Linear when cfg.use_gcn is off."""
    dt = compute_dtype(cfg.dtype)
    if cfg.use_gcn:
        return ChebConv(features, graph, cfg.cheb_k, cfg.graph_impl, dt, name=name)
    return NodeLinear(features, dt, name=name)


class ResChebGC(nn.Module):
    """x + G2(G1(x)), G = ChebConv -> ReLU -> Dropout;  (B, N, d) -> (B, N, d)."""
    cfg: GraFormerConfig
    graph: Any

    @nn.compact
    def __call__(self, x, deterministic: bool):
        h = x
        for i in range(2):
            h = nn.relu(graph_conv(self.cfg, self.graph, self.cfg.hidden, f"gconv{i + 1}")(h))
            h = Dropout(self.cfg.gconv_dropout)(h, deterministic)
        return x + h


class GraFormer(nn.Module):
    """(x (B, N, Cin) or a NodeSum of that shape, train) -> (B, N, Cout) over the static `graph`
    (N nodes)."""
    cfg: GraFormerConfig
    graph: Any

    @nn.compact
    def __call__(self, x, train: bool = False):
        cfg = self.cfg
        n = int(self.graph.num_nodes)
        if x.ndim != 3 or x.shape[1:] != (n, cfg.in_features):
            raise ValueError(f"GraFormer expects (B, {n}, {cfg.in_features}), got {x.shape}")
        det = not train
        h = graph_conv(cfg, self.graph, cfg.hidden, "input")(x)
        for i in range(cfg.num_layers):
            if cfg.use_transformer:
                h = GraAttention(cfg, self.graph, name=f"attention{i}")(h, det)
            h = ResChebGC(cfg, self.graph, name=f"gconv{i}")(h, det)
        return graph_conv(cfg, self.graph, cfg.out_features, "output")(h).astype(jnp.float32)
