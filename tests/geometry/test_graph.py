import numpy as np
import jax
import jax.numpy as jnp

from sgf_jax.geometry import graph
from sgf_jax.geometry.icosphere import icosphere as make_icosphere


def test_icosphere_counts():
    for level, (nv, nf) in {0: (12, 20), 2: (162, 320), 4: (2562, 5120)}.items():
        v, f = make_icosphere(level)
        assert v.shape == (nv, 3) and f.shape == (nf, 3)
        assert v.dtype == np.float32 and f.dtype == np.int32
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1, atol=1e-6)
    v, f = make_icosphere(2)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all((n * v[f].mean(1)).sum(1) > 0)  # outward winding


def _dense_reference(faces, n):
    a = np.zeros((n, n))
    for tri in faces:
        for i in range(3):
            s, r = tri[i], tri[(i + 1) % 3]
            a[s, r] = a[r, s] = 1
    a += np.eye(n)
    d = a.sum(1)
    return a / np.sqrt(np.outer(d, d))


def test_mesh_graph_weights_equal_dense_reference():
    v, f = make_icosphere(1)
    g = graph.mesh_graph(f, len(v))
    ref = _dense_reference(f, len(v))
    np.testing.assert_allclose(graph.dense_adjacency(g), ref, atol=1e-6)
    np.testing.assert_allclose(graph.dense_laplacian(g), np.eye(len(v)) - ref, atol=1e-6)
    assert np.all(np.diff(g.receivers) >= 0)
    x = np.random.default_rng(0).normal(size=(len(v), 4)).astype(np.float32)
    ax = jax.ops.segment_sum(g.weights[:, None] * jnp.asarray(x)[g.senders], g.receivers,
                             g.num_nodes)
    np.testing.assert_allclose(np.asarray(ax), ref @ x, atol=1e-5)


def test_union_is_block_diagonal():
    v1, f1 = make_icosphere(0)
    v2, f2 = make_icosphere(1)
    g1, g2 = graph.mesh_graph(f1, len(v1)), graph.mesh_graph(f2, len(v2))
    u = graph.union(g1, g2)
    assert u.num_nodes == len(v1) + len(v2)
    d = graph.dense_laplacian(u)
    n1 = len(v1)
    np.testing.assert_allclose(d[:n1, :n1], graph.dense_laplacian(g1))
    np.testing.assert_allclose(d[n1:, n1:], graph.dense_laplacian(g2))
    assert np.all(d[:n1, n1:] == 0) and np.all(d[n1:, :n1] == 0)


def test_unique_edges_and_bad_faces():
    f = np.array([[0, 1, 2], [2, 1, 3], [3, 3, 1]])
    np.testing.assert_array_equal(graph.unique_edges(f), [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]])
    try:
        graph.mesh_graph(f, 3)
    except ValueError as e:
        assert "faces" in str(e)
    else:
        raise AssertionError("expected ValueError")
