"""Sparse propagation y = A x over a static mesh graph, in several exact forms.

A is the (N, N) matrix with entries A[r_e, s_e] += w_e for the edges e of a graph given as
static numpy edge lists (senders, receivers, weights), e.g. `geometry.graph.MeshGraph` holding
A_hat = D^-1/2 (A + I) D^-1/2. Every form computes the same y = A x; they differ only in speed:

- 'dense': materialises A (N x N) and uses a matmul. Baseline and test reference only.
- 'segment_sum': gather the senders' rows, scale, `jax.ops.segment_sum` over receivers.
- 'sorted_segment': the same with edges sorted by receiver (`indices_are_sorted=True`).
- 'gather': padded-neighbour tables. Mesh degrees are small, so every node's incoming edges are
  laid out in a table of width D (the typical degree, chosen per graph) and
  y[i] = sum_d W[i, d] x[nbr[i, d]]: D row gathers and a weighted sum, no scatter. The few edges
  of rare high-degree vertices (fan poles) that do not fit go to a short overflow list, added by
  a small scatter. The transpose (backward pass) is again a gather, through the reverse table (edges
  grouped by sender), in a custom_vjp. The edge weights may be traced (learned per-edge
  adjacency); their gradient is the per-edge dot product <g[r_e], x[s_e]>.
'auto' picks 'gather' (fastest XLA form on CPU in benchmarks/chebconv.py).

The GraFormers' ChebConv needs the Chebyshev terms T_k(L) X (L = I - A) or their Clenshaw sum,
not single propagations: `chebyshev_layer` (the whole layer, sum_k T_k(L) X W_k + b),
`chebyshev_basis` and `chebyshev_sum` compose them from `propagate` in any form above, or, with
impl 'cpu_kernel' ('auto' where it can: float32 on one CPU device, static edge weights, outside
conv3d.portable()), run each as one C++ kernel (cpu_conv3d.cc, through the XLA FFI) over A's CSR
rows: every term one pass from cache; the layer kernel also does the projections, block by block,
so the (B, N, (K + 1) F) basis is never written. Basis and sum are each other's transpose, so each
one's gradient is the other over A^T; the layer's input gradient is the layer over A^T. With
traced (learned) weights they compose from 'gather'.

Feature layout: x is (B, N, F) (batch, node, feature); the node axis is axis 1.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.models import cpu_kernels

IMPLS = ("dense", "segment_sum", "sorted_segment", "gather")
CHEB_IMPLS = IMPLS + ("cpu_kernel",)  # forms of chebyshev_basis / chebyshev_sum


class EdgeTables(NamedTuple):
    """Static (numpy) index tables of one graph; E edges, N nodes.

    senders, receivers: (E,) int32 edge list (A[receivers[e], senders[e]] = w[e]).
    order: (E,) int32 permutation sorting the edges by receiver (for 'sorted_segment').
    fwd_src: (N, Df) int32 sender of the d-th incoming edge of node i (0 where padded).
    fwd_edge: (N, Df) int32 its edge id (E where padded: points at an appended zero weight).
    fwd_over: (Eo,) int32 ids of the incoming edges that did not fit the table (slot >= Df).
    rev_dst: (N, Dr) int32 receiver of the d-th outgoing edge of node j (0 where padded).
    rev_edge: (N, Dr) int32 its edge id (E where padded).
    rev_over: (Er,) int32 ids of the outgoing edges that did not fit.
    num_nodes: N.
    """
    senders: np.ndarray
    receivers: np.ndarray
    order: np.ndarray
    fwd_src: np.ndarray
    fwd_edge: np.ndarray
    fwd_over: np.ndarray
    rev_dst: np.ndarray
    rev_edge: np.ndarray
    rev_over: np.ndarray
    num_nodes: int


def _table_width(counts: np.ndarray, overflow_cost: float = 4.0) -> int:
    """Width D minimising N * D + overflow_cost * (edges beyond D): the typical degree."""
    best, best_cost = 1, None
    for d in range(1, int(counts.max(initial=1)) + 1):
        cost = counts.size * d + overflow_cost * np.maximum(counts - d, 0).sum()
        if best_cost is None or cost < best_cost:
            best, best_cost = d, cost
    return best


def _pad_table(group: np.ndarray, other: np.ndarray, num_nodes: int, num_edges: int):
    """Groups edge ids by `group` node: (N, D) tables of the other endpoint and the edge id, and
    the ids of the edges beyond slot D (the overflow)."""
    order = np.argsort(group, kind="stable")
    counts = np.bincount(group, minlength=num_nodes)
    width = _table_width(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(num_edges) - np.repeat(starts, counts)  # position within its group
    fits = slot < width
    edge = np.full((num_nodes, width), num_edges, np.int32)
    node = np.zeros((num_nodes, width), np.int32)
    edge[group[order][fits], slot[fits]] = order[fits]
    node[group[order][fits], slot[fits]] = other[order][fits]
    return node, edge, np.sort(order[~fits]).astype(np.int32)


def edge_tables(senders, receivers, num_nodes: int) -> EdgeTables:
    """Builds the static tables of a graph from its (E,) sender / receiver lists (numpy)."""
    senders = np.asarray(senders, np.int32)
    receivers = np.asarray(receivers, np.int32)
    if senders.shape != receivers.shape or senders.ndim != 1:
        raise ValueError(f"senders {senders.shape} and receivers {receivers.shape} must be equal (E,)")
    if senders.size and (min(senders.min(), receivers.min()) < 0
                         or max(senders.max(), receivers.max()) >= num_nodes):
        raise ValueError(f"edge indices must lie in [0, {num_nodes})")
    num_edges = senders.size
    fwd_src, fwd_edge, fwd_over = _pad_table(receivers, senders, num_nodes, num_edges)
    rev_dst, rev_edge, rev_over = _pad_table(senders, receivers, num_nodes, num_edges)
    order = np.argsort(receivers, kind="stable").astype(np.int32)
    return EdgeTables(senders, receivers, order, fwd_src, fwd_edge, fwd_over, rev_dst, rev_edge,
                      rev_over, int(num_nodes))


@functools.lru_cache(maxsize=64)
def _cached_tables(senders_bytes: bytes, receivers_bytes: bytes, num_nodes: int) -> EdgeTables:
    return edge_tables(np.frombuffer(senders_bytes, np.int32), np.frombuffer(receivers_bytes, np.int32),
                       num_nodes)


def tables_of(graph) -> EdgeTables:
    """EdgeTables of a MeshGraph-like object (senders, receivers, num_nodes), cached by content."""
    return _cached_tables(np.asarray(graph.senders, np.int32).tobytes(),
                          np.asarray(graph.receivers, np.int32).tobytes(), int(graph.num_nodes))


# --- the forms -------------------------------------------------------------------------------

def _dense(x, w, t: EdgeTables):
    n = t.num_nodes
    a = jnp.zeros((n, n), w.dtype).at[t.receivers, t.senders].add(w)  # (N, N)
    return jnp.einsum("ij,bjf->bif", a.astype(x.dtype), x)


def _segment(x, w, t: EdgeTables, sort: bool):
    senders, receivers = t.senders, t.receivers
    if sort:
        senders, receivers, w = senders[t.order], receivers[t.order], w[t.order]
    msg = x[:, senders, :] * w.astype(x.dtype)[None, :, None]  # (B, E, F)
    msg = jnp.swapaxes(msg, 0, 1)  # (E, B, F): segment axis first
    y = jax.ops.segment_sum(msg, receivers, num_segments=t.num_nodes, indices_are_sorted=sort)
    return jnp.swapaxes(y, 0, 1)  # (B, N, F)


def _gather_apply(x, w_ext, src, edge, over, over_src, over_dst):
    """y[:, i] = sum_d w[edge[i, d]] x[:, src[i, d]] + overflow edges;  x (B, N, F), tables (N, D).

    over: (Eo,) edge ids beyond the table, from over_src[e] to over_dst[e] (scatter-added)."""
    # A barrier keeps XLA from fusing x's producer into each of the D gathers (recomputing it D
    # times, e.g. a previous propagation: D^2 gathers).
    x = jax.lax.optimization_barrier(x)
    w_pad = w_ext[edge]  # (N, D), padded slots -> 0
    y = None
    for d in range(src.shape[1]):  # D row gathers, fused into one weighted sum
        term = x[:, src[:, d], :] * w_pad[None, :, d, None]
        y = term if y is None else y + term
    if over.size:  # the few edges beyond the table: a small scatter-add into y
        y = y.at[:, over_dst, :].add(x[:, over_src, :] * w_ext[over][None, :, None])  # (B, Eo, F)
    return y


def _ext(w, dtype):
    return jnp.concatenate([w, jnp.zeros((1,), w.dtype)]).astype(dtype)  # (E+1,), pad -> 0


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _gather(x, w, t: EdgeTables):
    return _gather_apply(x, _ext(w, x.dtype), t.fwd_src, t.fwd_edge, t.fwd_over,
                         t.senders[t.fwd_over], t.receivers[t.fwd_over])


def _gather_fwd(x, w, t):
    return _gather(x, w, t), (x, w)


def _gather_bwd(t, res, g):
    x, w = res
    # A^T g through the reverse table (edges grouped by sender).
    gx = _gather_apply(g, _ext(w, g.dtype), t.rev_dst, t.rev_edge, t.rev_over,
                       t.receivers[t.rev_over], t.senders[t.rev_over])
    # d loss / d w_e = <g[r_e], x[s_e]>, in the forward table's (N, Df) slots (+ the overflow),
    # scattered back to edge order (E scalars).
    gw_pad = jnp.stack([jnp.einsum("bnf,bnf->n", g, x[:, t.fwd_src[:, d], :])
                        for d in range(t.fwd_src.shape[1])], axis=1)  # (N, Df)
    gw = jnp.zeros((len(t.senders) + 1,), jnp.float32).at[t.fwd_edge.reshape(-1)].add(
        gw_pad.reshape(-1).astype(jnp.float32))[:-1]
    if t.fwd_over.size:
        o = t.fwd_over
        gw = gw.at[o].add(jnp.einsum("bef,bef->e", g[:, t.receivers[o], :], x[:, t.senders[o], :]))
    return gx.astype(x.dtype), gw.astype(w.dtype)


_gather.defvjp(_gather_fwd, _gather_bwd)


# The tables are numpy arrays, so make them hashable for nondiff_argnums via a thin wrapper.
class _Static:
    __slots__ = ("t",)

    def __init__(self, t):
        self.t = t

    def __hash__(self):
        return id(self.t)

    def __eq__(self, other):
        return isinstance(other, _Static) and other.t is self.t

    def __getattr__(self, name):
        return getattr(self.t, name)


def propagate(x: jax.Array, weights: jax.Array, tables: EdgeTables, impl: str = "auto") -> jax.Array:
    """y = A x for x (B, N, F) and edge weights (E,) (numpy or traced); returns (B, N, F).

    impl: one of IMPLS or 'auto'; 'cpu_kernel' (a Chebyshev form) runs single propagations as 'gather'."""
    if x.ndim != 3 or x.shape[1] != tables.num_nodes:
        raise ValueError(f"x must be (B, N={tables.num_nodes}, F), got {x.shape}")
    weights = jnp.asarray(weights)
    if weights.shape != tables.senders.shape:
        raise ValueError(f"weights must be (E={tables.senders.size},), got {weights.shape}")
    impl = "gather" if impl in ("auto", "cpu_kernel") else impl
    if impl == "dense":
        return _dense(x, weights, tables)
    if impl == "segment_sum":
        return _segment(x, weights, tables, sort=False)
    if impl == "sorted_segment":
        return _segment(x, weights, tables, sort=True)
    if impl == "gather":
        return _gather(x, weights, _Static(tables))
    raise ValueError(f"unknown graph propagation impl {impl!r}; expected one of {('auto',) + IMPLS}")


# --- Chebyshev terms ----------------------------------------------------------------------------

class Csr(NamedTuple):
    """A in compressed rows (rows = receivers): rowptr (N + 1,), col (E,) int32, val (E,) float32."""
    rowptr: np.ndarray
    col: np.ndarray
    val: np.ndarray


class CsrPair(NamedTuple):
    fwd: Csr  # A
    rev: Csr  # A^T


def _csr(rows: np.ndarray, cols: np.ndarray, w: np.ndarray, n: int) -> Csr:
    order = np.argsort(rows, kind="stable")
    ptr = np.zeros(n + 1, np.int32)
    ptr[1:] = np.cumsum(np.bincount(rows, minlength=n))
    return Csr(ptr, cols[order].astype(np.int32), w[order].astype(np.float32))


@functools.lru_cache(maxsize=64)
def _cached_csr(senders: bytes, receivers: bytes, weights: bytes, n: int) -> CsrPair:
    s, r = np.frombuffer(senders, np.int32), np.frombuffer(receivers, np.int32)
    w = np.frombuffer(weights, np.float32)
    return CsrPair(_csr(r, s, w, n), _csr(s, r, w, n))


def csr_pair(weights: np.ndarray, tables: EdgeTables) -> CsrPair:
    """The CSR forms of A and A^T for static edge weights, cached by content."""
    return _cached_csr(tables.senders.tobytes(), tables.receivers.tobytes(),
                       np.asarray(weights, np.float32).tobytes(), tables.num_nodes)


def _static_weights(weights):
    """weights as numpy, or None where they are traced (learned)."""
    try:
        return np.asarray(weights, np.float32)
    except jax.errors.TracerArrayConversionError:
        return None


def _cheb_form(impl: str, x, weights):
    """('cpu_kernel', numpy weights) or (an XLA form, weights) for this call."""
    if impl not in ("auto",) + CHEB_IMPLS:
        raise ValueError(f"unknown graph propagation impl {impl!r}; expected one of {('auto',) + CHEB_IMPLS}")
    if impl not in ("auto", "cpu_kernel"):
        return impl, weights
    w = _static_weights(weights)
    if cpu_kernels.in_portable() or x.size == 0:  # exports: pure XLA, same function
        return "gather", weights
    if w is not None and cpu_kernels.usable(x.dtype):
        return "cpu_kernel", w
    if impl == "cpu_kernel":
        raise ValueError(
            "graph impl 'cpu_kernel' needs float32 features on a single CPU device, static (not learned) "
            f"edge weights and the built C++ kernels (got dtype {x.dtype}, {jax.device_count()} "
            f"{jax.default_backend()} device(s), {'static' if w is not None else 'traced'} weights, "
            f"kernels {'built' if cpu_kernels.load() is not None else 'unavailable'}); use 'auto' or 'gather'")
    return "gather", weights


def _ffi_basis(x, a: Csr, k: int):
    out = jax.ShapeDtypeStruct(x.shape[:-1] + ((k + 1) * x.shape[-1],), jnp.float32)
    return jax.ffi.ffi_call(cpu_kernels.CHEB_BASIS_TARGET, out, vmap_method="sequential")(
        x, a.rowptr, a.col, a.val)


def _ffi_sum(y, a: Csr, k: int):
    f = y.shape[-1] // (k + 1)
    scratch = (min(max(k - 1, 0), 2),) + y.shape[:-1] + (f,) if k >= 2 else (1,)
    out = (jax.ShapeDtypeStruct(y.shape[:-1] + (f,), jnp.float32), jax.ShapeDtypeStruct(scratch, jnp.float32))
    return jax.ffi.ffi_call(cpu_kernels.CHEB_SUM_TARGET, out, vmap_method="sequential")(
        y, a.rowptr, a.col, a.val)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _kernel_basis(x, ops: _Static, k: int):
    return _ffi_basis(x, ops.fwd, k)


def _kernel_basis_fwd(x, ops, k):
    return _kernel_basis(x, ops, k), None


def _kernel_basis_bwd(ops, k, _, g):  # d/dx sum_k <g_k, T_k(L) x> = sum_k T_k(L^T) g_k
    return (_ffi_sum(g.astype(jnp.float32), ops.rev, k),)


_kernel_basis.defvjp(_kernel_basis_fwd, _kernel_basis_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _kernel_sum(y, ops: _Static, k: int):
    return _ffi_sum(y, ops.fwd, k)


def _kernel_sum_fwd(y, ops, k):
    return _kernel_sum(y, ops, k), None


def _kernel_sum_bwd(ops, k, _, g):  # d/dy_k <g, sum_k T_k(L) y_k> = T_k(L^T) g
    return (_ffi_basis(g.astype(jnp.float32), ops.rev, k),)


_kernel_sum.defvjp(_kernel_sum_fwd, _kernel_sum_bwd)


def _check_cheb(x, tables: EdgeTables, k: int, what: str):
    if x.ndim != 3 or x.shape[1] != tables.num_nodes:
        raise ValueError(f"{what} must be (B, N={tables.num_nodes}, F), got {x.shape}")
    if k < 0:
        raise ValueError(f"Chebyshev order k must be >= 0, got {k}")


def chebyshev_basis(x: jax.Array, weights, tables: EdgeTables, k: int, impl: str = "auto") -> jax.Array:
    """[T_0(L) x, ..., T_k(L) x] along the last axis, L = I - A, T_k = 2 L T_{k-1} - T_{k-2};
    x (B, N, F) -> (B, N, (k + 1) F). k propagations."""
    _check_cheb(x, tables, k, "x")
    form, w = _cheb_form(impl, x, weights)
    if form == "cpu_kernel":
        return _kernel_basis(x, _Static(csr_pair(w, tables)), k) if k else x
    lap = lambda v: v - propagate(v, w, tables, form)
    terms = [x]
    if k >= 1:
        terms.append(lap(x))
    for _ in range(2, k + 1):
        terms.append(2.0 * lap(terms[-1]) - terms[-2])
    return jnp.concatenate(terms, axis=-1)


def chebyshev_sum(y: jax.Array, weights, tables: EdgeTables, k: int, impl: str = "auto") -> jax.Array:
    """sum_j T_j(L) y_j for y (B, N, (k + 1) F) = [y_0, ..., y_k] along the last axis -> (B, N, F),
    by Clenshaw's recurrence (b_k = y_k, b_j = y_j + 2 L b_{j+1} - b_{j+2}, out = y_0 + L b_1 - b_2):
    k propagations."""
    _check_cheb(y, tables, k, "y")
    if y.shape[-1] % (k + 1):
        raise ValueError(f"y's last axis ({y.shape[-1]}) must be (k + 1) * F for k = {k}")
    form, w = _cheb_form(impl, y, weights)
    if form == "cpu_kernel":
        return _kernel_sum(y, _Static(csr_pair(w, tables)), k) if k else y
    f = y.shape[-1] // (k + 1)
    ys = [y[..., j * f:(j + 1) * f] for j in range(k + 1)]
    if k == 0:
        return ys[0]
    lap = lambda v: v - propagate(v, w, tables, form)
    b1, b2 = ys[k], None
    for j in range(k - 1, 0, -1):
        b1, b2 = ys[j] + 2.0 * lap(b1) - (0.0 if b2 is None else b2), b1
    return ys[0] + lap(b1) - (0.0 if b2 is None else b2)


def _ffi_layer(x, kernel, bias, a: Csr, project_first: bool):
    """sum_k T_k(L) x W_k + bias by the C++ kernel; x (..., N, F), kernel (K+1, F, O), bias (O,)."""
    k1, f, o = kernel.shape
    vw = cpu_kernels.load().vector_width
    kp = jnp.pad(kernel, ((0, 0), (0, 0), (0, -o % vw)))
    lead = x.shape[:-1]
    if project_first:
        scratch = (min(k1 - 1, 2),) + lead + (o,)
    else:
        scratch = lead + ((k1 - 2) * f,)
    if np.prod(scratch) == 0:
        scratch = (1,)
    out = (jax.ShapeDtypeStruct(lead + (o,), jnp.float32), jax.ShapeDtypeStruct(scratch, jnp.float32))
    return jax.ffi.ffi_call(cpu_kernels.CHEB_LAYER_TARGET, out, vmap_method="sequential")(
        x, a.rowptr, a.col, a.val, kp, bias, project_first=np.int64(project_first))[0]


def _ffi_wgrad(u, g, a: Csr, k: int):
    """(k + 1, F, O) = basis(u)^T g summed over (batch, node) rows, by the C++ kernel."""
    f, o = u.shape[-1], g.shape[-1]
    scratch = u.shape[:-1] + ((k - 1) * f,) if k >= 2 else (1,)
    out = (jax.ShapeDtypeStruct((k + 1, f, o), jnp.float32), jax.ShapeDtypeStruct(scratch, jnp.float32))
    return jax.ffi.ffi_call(cpu_kernels.CHEB_WGRAD_TARGET, out, vmap_method="sequential")(
        u, a.rowptr, a.col, a.val, g)[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _kernel_layer(x, kernel, bias, ops: _Static, k: int):
    f, o = kernel.shape[1:]
    return _ffi_layer(x, kernel, bias, ops.fwd, f > o or k == 0)


def _kernel_layer_fwd(x, kernel, bias, ops, k):
    return _kernel_layer(x, kernel, bias, ops, k), (x, kernel)


def _kernel_layer_bwd(ops, k, res, g):
    x, kernel = res
    g = g.astype(jnp.float32)
    f, o = kernel.shape[1:]
    # x: the same layer over A^T with the transposed projections (propagations on min(F, O) features)
    gx = _ffi_layer(g, kernel.transpose(0, 2, 1), jnp.zeros((f,), jnp.float32), ops.rev, o > f or k == 0)
    # W_k: (T_k(L) x)^T g = x^T T_k(L^T) g, by the kernel that builds the basis of the side with
    # fewer features block by block in cache (no residual, nothing written out); dead code, removed
    # by XLA, where W is not differentiated
    if f <= o:
        gk = _ffi_wgrad(x, g, ops.fwd, k)
    else:
        gk = _ffi_wgrad(g, x, ops.rev, k).transpose(0, 2, 1)
    return gx, gk, jnp.sum(g, axis=(0, 1))


_kernel_layer.defvjp(_kernel_layer_fwd, _kernel_layer_bwd)


def chebyshev_layer(x: jax.Array, kernel: jax.Array, bias: jax.Array, weights, tables: EdgeTables, k: int,
                    impl: str = "auto") -> jax.Array:
    """The ChebConv layer sum_j T_j(L) x W_j + bias;  x (B, N, F), kernel (k + 1, F, O), bias (O,)
    -> (B, N, O). The propagations run on min(F, O) features: the basis of x projected in one
    matmul (F <= O), or the projections first and their Clenshaw sum (F > O). On 'cpu_kernel' the
    whole layer is one C++ call and so is its input gradient (the same layer over A^T with the
    transposed W_j), and so is the weight gradient (the basis rebuilt block by block in cache: no
    (B, N, (k + 1) F) residual)."""
    _check_cheb(x, tables, k, "x")
    if kernel.shape[:2] != (k + 1, x.shape[-1]) or kernel.ndim != 3 or bias.shape != kernel.shape[2:]:
        raise ValueError(f"kernel must be (k + 1 = {k + 1}, F = {x.shape[-1]}, O) and bias (O,), got "
                         f"{kernel.shape} and {bias.shape}")
    form, w = _cheb_form(impl, x, weights)
    if form == "cpu_kernel" and kernel.dtype == bias.dtype == jnp.float32:
        return _kernel_layer(x, kernel, bias, _Static(csr_pair(w, tables)), k)
    f, o = kernel.shape[1:]
    form = "gather" if form == "cpu_kernel" else form
    if f > o:
        y = x @ kernel.transpose(1, 0, 2).reshape(f, (k + 1) * o)  # [x W_0, ..., x W_k]
        out = chebyshev_sum(y, w, tables, k, form)
    else:
        out = chebyshev_basis(x, w, tables, k, form) @ kernel.reshape(-1, o)
    return out + bias
