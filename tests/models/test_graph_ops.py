"""Sparse propagation forms and ChebConv against dense numpy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import Delaunay

from sgf_jax.geometry.graph import dense_laplacian, mesh_graph
from sgf_jax.models import graph_ops
from sgf_jax.models.graformer import ChebConv


def random_mesh_graph(n=40, seed=0):
    pts = np.random.default_rng(seed).uniform(size=(n, 2))
    return mesh_graph(Delaunay(pts).simplices.astype(np.int32), n)


def hub_graph(n=30, seed=1):
    """Random directed graph with one high in-degree node, so the gather form overflows."""
    rng = np.random.default_rng(seed)
    s, r = rng.integers(0, n, 200), rng.integers(0, n, 200)
    r[:40] = 3
    return s.astype(np.int32), r.astype(np.int32), rng.normal(size=200).astype(np.float32), n


def test_tables_cover_every_edge_once():
    s, r, _, n = hub_graph()
    t = graph_ops.edge_tables(s, r, n)
    assert t.fwd_over.size > 0  # the hub does not fit the table
    fwd = np.concatenate([t.fwd_edge[t.fwd_edge < len(s)], t.fwd_over])
    rev = np.concatenate([t.rev_edge[t.rev_edge < len(s)], t.rev_over])
    np.testing.assert_array_equal(np.sort(fwd), np.arange(len(s)))
    np.testing.assert_array_equal(np.sort(rev), np.arange(len(s)))
    rows = np.nonzero(t.fwd_edge < len(s))
    np.testing.assert_array_equal(r[t.fwd_edge[rows]], rows[0])  # grouped by receiver
    np.testing.assert_array_equal(s[t.fwd_edge[rows]], t.fwd_src[rows])


def test_bad_edges_are_refused():
    with pytest.raises(ValueError, match="edge indices"):
        graph_ops.edge_tables([0, 5], [1, 2], 3)
    t = graph_ops.edge_tables([0, 1], [1, 2], 3)
    with pytest.raises(ValueError, match="unknown graph propagation impl"):
        graph_ops.propagate(jnp.zeros((1, 3, 2)), np.ones(2, np.float32), t, "nope")


def test_all_forms_agree_values_and_gradients():
    s, r, w, n = hub_graph()
    t = graph_ops.edge_tables(s, r, n)
    a = np.zeros((n, n))
    np.add.at(a, (r, s), w)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, n, 5)).astype(np.float32))
    ref_y = np.einsum("ij,bjf->bif", a, np.asarray(x, np.float64))

    @jax.jit
    def run(x, w):
        res = {}
        for impl in graph_ops.IMPLS:
            f = lambda x, w: jnp.sum(jnp.sin(graph_ops.propagate(x, w, t, impl)))
            res[impl] = graph_ops.propagate(x, w, t, impl), jax.grad(f, argnums=(0, 1))(x, w)
        return res

    res = run(x, jnp.asarray(w))
    grads = {}
    for impl, (y, grads[impl]) in res.items():
        np.testing.assert_allclose(y, ref_y, atol=1e-5, err_msg=impl)
    # analytic: dL/dx = A^T cos(Ax), dL/dw_e = <cos(Ax)[r_e], x[s_e]>
    c = np.cos(ref_y)
    gx = np.einsum("ij,bif->bjf", a, c)
    gw = np.einsum("bef,bef->e", c[:, r], np.asarray(x)[:, s])
    for impl, (g1, g2) in grads.items():
        np.testing.assert_allclose(g1, gx, atol=1e-4, err_msg=impl)
        np.testing.assert_allclose(g2, gw, atol=1e-4, err_msg=impl)


def cheb_reference(x, lap, kernel, bias):
    """sum_k T_k(L) X W_k + b in float64 numpy, T0 = I, T1 = L, T2 = 2 L^2 - I."""
    n = lap.shape[0]
    t = [np.eye(n), lap]
    for _ in range(2, kernel.shape[0]):
        t.append(2 * lap @ t[-1] - t[-2])
    return sum(np.einsum("ij,bjc,cf->bif", t[k], x, kernel[k]) for k in range(kernel.shape[0])) + bias


@pytest.mark.parametrize("cin,cout", [(12, 4), (4, 6)])  # project-first and basis-first paths
def test_chebconv_equals_dense_chebyshev(cin, cout):
    g = random_mesh_graph()
    lap = dense_laplacian(g)
    x = np.random.default_rng(3).normal(size=(2, g.num_nodes, cin)).astype(np.float32)
    params = ChebConv(cout, g, 2).init(jax.random.PRNGKey(0), x)
    params = jax.tree.map(lambda p: p + 0.1, params)  # non-zero bias, larger kernel
    kern = np.asarray(params["params"]["kernel"], np.float64)
    assert kern.shape == (3, cin, cout)
    ref = cheb_reference(x.astype(np.float64), lap, kern, np.asarray(params["params"]["bias"]))

    @jax.jit
    def run(params, x):  # every form's output and gradients, one compile
        res = {}
        for impl in graph_ops.IMPLS:
            conv = ChebConv(cout, g, 2, impl)
            res[impl] = (conv.apply(params, x),
                         jax.grad(lambda p, x: jnp.sum(conv.apply(p, x) ** 2), argnums=(0, 1))(params, x))
        return res

    res = run(params, x)
    for impl, (y, grads) in res.items():
        np.testing.assert_allclose(y, ref, atol=1e-5, rtol=1e-5, err_msg=impl)
        for a, b in zip(jax.tree.leaves(res["dense"][1]), jax.tree.leaves(grads)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=impl)


def test_chebconv_init_scale_is_the_official_xavier():
    g = random_mesh_graph()
    params = ChebConv(64, g, 2).init(jax.random.PRNGKey(0), jnp.zeros((1, g.num_nodes, 96)))
    k = np.asarray(params["params"]["kernel"])
    want = np.sqrt(2.0 / (4 * 96 * 64))  # torch xavier_normal_ of the (K+1, 1, Cin, Cout) weight
    assert abs(k.std() / want - 1) < 0.05
