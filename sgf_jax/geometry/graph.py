"""Mesh graphs as static edge lists (STYLE 7) for ChebConv / GraphNet.

A_hat = D^-1/2 (A + I) D^-1/2, with A the binary symmetric vertex adjacency of the faces and D the
degree of A + I. The graph Laplacian used by the networks is L = I - A_hat.
"""
from typing import NamedTuple

import numpy as np


class MeshGraph(NamedTuple):
    """A sparse normalised adjacency A_hat as a directed edge list (self-loops included).

    Fields:
      senders: (E,) int32 source node of each entry (the column of A_hat).
      receivers: (E,) int32 destination node (the row of A_hat); entries sorted by receiver, then
        sender, so segment sums over receivers see sorted segment ids.
      weights: (E,) float32 A_hat[receiver, sender] = 1 / sqrt(d_r d_s), d = degree in A + I.
      num_nodes: int N, static (use as `num_segments`).
    Apply A_hat x as segment_sum(weights[:, None] * x[senders], receivers, num_nodes); L x = x - A_hat x.
    """

    senders: np.ndarray
    receivers: np.ndarray
    weights: np.ndarray
    num_nodes: int


def unique_edges(faces) -> np.ndarray:
    """(F, 3) triangle faces -> (E, 2) int32 undirected edges (i < j), sorted, unique."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces: expected (F, 3), got shape {faces.shape}")
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]  # degenerate faces repeat a vertex
    return np.unique(e, axis=0).astype(np.int32)


def mesh_graph(faces, num_nodes: int) -> MeshGraph:
    """Normalised adjacency with self-loops of a triangle mesh with `num_nodes` vertices."""
    faces = np.asarray(faces)
    if faces.size and (faces.min() < 0 or faces.max() >= num_nodes):
        raise ValueError(f"faces: indices must lie in [0, {num_nodes}), got "
                         f"[{faces.min()}, {faces.max()}]")
    e = unique_edges(faces).astype(np.int64)  # (E, 2)
    loops = np.arange(num_nodes, dtype=np.int64)
    senders = np.concatenate([e[:, 0], e[:, 1], loops])
    receivers = np.concatenate([e[:, 1], e[:, 0], loops])
    order = np.lexsort((senders, receivers))
    senders, receivers = senders[order], receivers[order]
    degree = np.bincount(receivers, minlength=num_nodes).astype(np.float64)  # of A + I
    weights = 1.0 / np.sqrt(degree[senders] * degree[receivers])
    return MeshGraph(senders.astype(np.int32), receivers.astype(np.int32),
                     weights.astype(np.float32), int(num_nodes))


def union(g1: MeshGraph, g2: MeshGraph) -> MeshGraph:
    """Block-diagonal union: g1's nodes first, g2's offset by g1.num_nodes (no cross edges)."""
    off = g1.num_nodes
    return MeshGraph(
        np.concatenate([g1.senders, g2.senders + off]).astype(np.int32),
        np.concatenate([g1.receivers, g2.receivers + off]).astype(np.int32),
        np.concatenate([g1.weights, g2.weights]).astype(np.float32),
        int(g1.num_nodes + g2.num_nodes))


def dense_adjacency(g: MeshGraph) -> np.ndarray:
    """(N, N) float64 A_hat (for tests and small references only)."""
    a = np.zeros((g.num_nodes, g.num_nodes))
    np.add.at(a, (g.receivers, g.senders), g.weights)
    return a


def dense_laplacian(g: MeshGraph) -> np.ndarray:
    """(N, N) float64 L = I - A_hat (for tests and small references only)."""
    return np.eye(g.num_nodes) - dense_adjacency(g)
