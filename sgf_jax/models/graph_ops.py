"""Sparse propagation y = A x over a static mesh graph, in several exact forms.

A is the (N, N) matrix with entries A[r_e, s_e] += w_e for the edges e of a graph given as
static numpy edge lists (senders, receivers, weights), e.g. `geometry.graph.MeshGraph` holding
A_hat = D^-1/2 (A + I) D^-1/2. Every form computes the same y = A x; they differ only in speed:

- 'dense': materialises A (N x N) and uses a matmul. Baseline and test reference only.
- 'segment_sum': gather the senders' rows, scale, `jax.ops.segment_sum` over receivers.
- 'sorted_segment': the same with edges sorted by receiver (`indices_are_sorted=True`).
- 'gather': padded-neighbour tables. Mesh degrees are small, so every node's incoming edges are
  padded to the maximum in-degree D and y[i] = sum_d W[i, d] x[nbr[i, d]]: D row gathers and a
  weighted sum, no scatter. Its transpose (the backward pass) is again a gather, through the
  reverse table (edges grouped by sender), in a custom_vjp. The edge weights may be traced (e.g.
  learned per-edge adjacency); their gradient is the per-edge dot product <g[r_e], x[s_e]>.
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
    rev_dst: (N, Dr) int32 receiver of the d-th outgoing edge of node j (0 where padded).
    rev_edge: (N, Dr) int32 its edge id (E where padded).
    fwd_pos: (E,) int32 flat index into (N * Df) of each edge's slot in the forward table.
    num_nodes: N.
    """
    senders: np.ndarray
    receivers: np.ndarray
    order: np.ndarray
    fwd_src: np.ndarray
    fwd_edge: np.ndarray
    rev_dst: np.ndarray
    rev_edge: np.ndarray
    fwd_pos: np.ndarray
    num_nodes: int


def _pad_table(group: np.ndarray, other: np.ndarray, num_nodes: int, num_edges: int):
    """Groups edge ids by `group` node: (N, D) tables of the other endpoint and the edge id."""
    order = np.argsort(group, kind="stable")
    counts = np.bincount(group, minlength=num_nodes)
    width = max(int(counts.max(initial=0)), 1)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(num_edges) - np.repeat(starts, counts)  # position within its group
    edge = np.full((num_nodes, width), num_edges, np.int32)
    node = np.zeros((num_nodes, width), np.int32)
    edge[group[order], slot] = order
    node[group[order], slot] = other[order]
    return node, edge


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
    fwd_src, fwd_edge = _pad_table(receivers, senders, num_nodes, num_edges)
    rev_dst, rev_edge = _pad_table(senders, receivers, num_nodes, num_edges)
    order = np.argsort(receivers, kind="stable").astype(np.int32)
    fwd_pos = np.zeros(num_edges, np.int32)
    flat = fwd_edge.reshape(-1)
    real = flat < num_edges
    fwd_pos[flat[real]] = np.nonzero(real)[0]
    return EdgeTables(senders, receivers, order, fwd_src, fwd_edge, rev_dst, rev_edge, fwd_pos,
                      int(num_nodes))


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


def _gather_apply(x, w_pad, src):
    """y[:, i] = sum_d w_pad[i, d] x[:, src[i, d]];  x (B, N, F), w_pad/src (N, D)."""
    y = None
    for d in range(src.shape[1]):  # D row gathers, fused into one weighted sum
        term = x[:, src[:, d], :] * w_pad[None, :, d, None]
        y = term if y is None else y + term
    return y


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _gather(x, w, t: EdgeTables):
    w_ext = jnp.concatenate([w, jnp.zeros((1,), w.dtype)]).astype(x.dtype)  # (E+1,), pad -> 0
    return _gather_apply(x, w_ext[t.fwd_edge], t.fwd_src)


def _gather_fwd(x, w, t):
    return _gather(x, w, t), (x, w)


def _gather_bwd(t, res, g):
    x, w = res
    w_ext = jnp.concatenate([w, jnp.zeros((1,), w.dtype)]).astype(g.dtype)
    gx = _gather_apply(g, w_ext[t.rev_edge], t.rev_dst)  # A^T g through the reverse table
    # d loss / d w_e = <g[r_e], x[s_e]>, computed in the forward table's (N, Df) slots, then
    # read back per edge (a gather of E scalars).
    gw_pad = jnp.stack([jnp.einsum("bnf,bnf->n", g, x[:, t.fwd_src[:, d], :])
                        for d in range(t.fwd_src.shape[1])], axis=1)  # (N, Df)
    gw = gw_pad.reshape(-1)[t.fwd_pos]  # (E,)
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
