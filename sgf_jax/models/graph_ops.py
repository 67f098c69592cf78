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
'auto' picks 'gather' (fastest on CPU in benchmarks/chebconv.py).

Feature layout: x is (B, N, F) (batch, node, feature); the node axis is axis 1.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

IMPLS = ("dense", "segment_sum", "sorted_segment", "gather")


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
    """y = A x for x (B, N, F) and edge weights (E,) (numpy or traced); returns (B, N, F)."""
    if x.ndim != 3 or x.shape[1] != tables.num_nodes:
        raise ValueError(f"x must be (B, N={tables.num_nodes}, F), got {x.shape}")
    weights = jnp.asarray(weights)
    if weights.shape != tables.senders.shape:
        raise ValueError(f"weights must be (E={tables.senders.size},), got {weights.shape}")
    impl = "gather" if impl == "auto" else impl
    if impl == "dense":
        return _dense(x, weights, tables)
    if impl == "segment_sum":
        return _segment(x, weights, tables, sort=False)
    if impl == "sorted_segment":
        return _segment(x, weights, tables, sort=True)
    if impl == "gather":
        return _gather(x, weights, _Static(tables))
    raise ValueError(f"unknown graph propagation impl {impl!r}; expected one of {('auto',) + IMPLS}")
