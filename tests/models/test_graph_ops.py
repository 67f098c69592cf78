"""Sparse propagation forms and ChebConv against dense numpy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import Delaunay

from sgf_jax.geometry.graph import dense_laplacian, mesh_graph
from sgf_jax.models import cpu_kernels, graph_ops
from sgf_jax.models.graformer import ChebConv, GraFormerConfig
from tests.models.kernels import kernels_or_skip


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
        for impl in graph_ops.CHEB_IMPLS if cpu_kernels.usable(jnp.float32) else graph_ops.IMPLS:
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


# --- the C++ Chebyshev kernels (graph_ops 'cpu_kernel') -----------------------------------------

def asymmetric_graph(n, seed=4):
    """A mesh graph whose edge weights are perturbed per direction, so A != A^T (the kernels'
    gradients run over A^T's own CSR rows)."""
    g = random_mesh_graph(n, seed)
    w = np.asarray(g.weights, np.float32) * np.random.default_rng(seed).uniform(0.5, 1.2, len(g.weights))
    return graph_ops.tables_of(g), w.astype(np.float32)


def dense_terms(tables, w, k):
    a = np.zeros((tables.num_nodes,) * 2)
    np.add.at(a, (tables.receivers, tables.senders), w)
    lap = np.eye(tables.num_nodes) - a
    t = [np.eye(tables.num_nodes), lap]
    for _ in range(2, k + 1):
        t.append(2 * lap @ t[-1] - t[-2])
    return t[:k + 1]


# (k, batch, F, O): both ways of evaluating the layer (basis first F <= O, project first F > O),
# K = 0..3, feature counts that are not multiples of the vector width, and batches that split by
# item (8) or, when the work is large enough for two threads, step by step over node rows (1, 3)
LAYER_CASES = [(0, 2, 5, 7), (1, 1, 16, 16), (2, 3, 64, 20), (2, 8, 20, 37), (3, 3, 37, 64), (3, 2, 24, 5)]


@pytest.mark.parametrize("k,batch,f,o", LAYER_CASES)
def test_kernel_layer_equals_dense_reference_and_gather(k, batch, f, o):
    kernels_or_skip()
    tables, w = asymmetric_graph(300)
    rng = np.random.default_rng(k)
    x = rng.normal(size=(batch, tables.num_nodes, f)).astype(np.float32)
    kern = (rng.normal(size=(k + 1, f, o)) * 0.3).astype(np.float32)
    bias = rng.normal(size=(o,)).astype(np.float32)
    t = dense_terms(tables, w, k)
    ref = sum(np.einsum("ij,bjf,fo->bio", t[j], x, kern[j]) for j in range(k + 1)) + bias

    @jax.jit
    def run(x, kern, bias):
        res = {}
        for impl in ("cpu_kernel", "gather"):
            f_ = lambda x, kern, bias: graph_ops.chebyshev_layer(x, kern, bias, w, tables, k, impl)
            res[impl] = f_(x, kern, bias), jax.grad(lambda *a: jnp.sum(jnp.sin(f_(*a))), argnums=(0, 1, 2))(
                x, kern, bias)
        return res

    res = run(x, kern, bias)
    np.testing.assert_allclose(res["cpu_kernel"][0], ref, rtol=1e-4, atol=1e-4)
    # the kernel gradient's partial sums are added in a fixed order: bitwise the same every run
    for a, b in zip(res["cpu_kernel"][1], run(x, kern, bias)["cpu_kernel"][1]):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(res["cpu_kernel"][1], res["gather"][1]):  # input, kernel and bias gradients
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())
    # the input gradient against the dense reference: sum_j T_j(L)^T cos(out) W_j^T
    c = np.cos(ref)
    gx = sum(np.einsum("ij,bio,fo->bjf", t[j], c, kern[j]) for j in range(k + 1))
    np.testing.assert_allclose(res["cpu_kernel"][1][0], gx, rtol=1e-4, atol=1e-4 * np.abs(gx).max())


def test_kernel_basis_and_sum_equal_dense_reference():
    kernels_or_skip()
    tables, w = asymmetric_graph(120)
    rng = np.random.default_rng(5)
    for k, batch, f in ((1, 2, 16), (2, 3, 37), (3, 1, 5)):
        t = dense_terms(tables, w, k)
        x = rng.normal(size=(batch, tables.num_nodes, f)).astype(np.float32)
        y = rng.normal(size=(batch, tables.num_nodes, (k + 1) * f)).astype(np.float32)
        basis = lambda x: graph_ops.chebyshev_basis(x, w, tables, k, "cpu_kernel")
        total = lambda y: graph_ops.chebyshev_sum(y, w, tables, k, "cpu_kernel")
        ref_b = np.concatenate([np.einsum("ij,bjf->bif", tj, x) for tj in t], -1)
        ref_s = sum(np.einsum("ij,bjf->bif", tj, y[..., j * f:(j + 1) * f]) for j, tj in enumerate(t))
        np.testing.assert_allclose(basis(x), ref_b, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(total(y), ref_s, rtol=1e-4, atol=1e-4)
        # each one's gradient is the other over A^T
        gb = jax.grad(lambda x: jnp.sum(jnp.sin(basis(x))))(x)
        cb = np.cos(ref_b)
        np.testing.assert_allclose(gb, sum(np.einsum("ij,bif->bjf", tj, cb[..., j * f:(j + 1) * f])
                                           for j, tj in enumerate(t)), rtol=1e-4, atol=1e-4)
        gs = jax.grad(lambda y: jnp.sum(jnp.sin(total(y))))(y)
        cs = np.cos(ref_s)
        np.testing.assert_allclose(gs, np.concatenate([np.einsum("ij,bif->bjf", tj, cs) for tj in t], -1),
                                   rtol=1e-4, atol=1e-4)


def test_auto_runs_the_kernel_only_where_it_may():
    """'auto': the C++ layer kernel in float32 on one CPU device; pure XLA ('gather') inside
    conv3d.portable() (exports), in bfloat16, and for learned (traced) edge weights."""
    kernels_or_skip()
    tables, w = asymmetric_graph(40)
    x = jnp.ones((2, tables.num_nodes, 4), jnp.float32)
    kern, bias = jnp.ones((3, 4, 4)) * 0.1, jnp.zeros((4,))
    hlo = lambda fn, *a: jax.jit(fn).lower(*a).as_text()
    layer = lambda x, kern, bias: graph_ops.chebyshev_layer(x, kern, bias, w, tables, 2)
    grad = jax.grad(lambda x, kern, bias: jnp.sum(layer(x, kern, bias)), argnums=(0, 1))
    assert cpu_kernels.CHEB_LAYER_TARGET in hlo(layer, x, kern, bias)
    text = hlo(grad, x, kern, bias)
    assert cpu_kernels.CHEB_LAYER_TARGET in text and cpu_kernels.CHEB_WGRAD_TARGET in text
    with cpu_kernels.portable():  # (new functions: jit's trace cache does not know the context)
        layer2 = lambda x, kern, bias: graph_ops.chebyshev_layer(x, kern, bias, w, tables, 2)
        grad2 = jax.grad(lambda x, kern, bias: jnp.sum(layer2(x, kern, bias)), argnums=(0, 1))
        assert "sgf_cheb" not in hlo(layer2, x, kern, bias) and "sgf_cheb" not in hlo(grad2, x, kern, bias)
        # an explicit 'cpu_kernel' traces to the same pure-XLA function there
        assert "sgf_cheb" not in hlo(lambda x: graph_ops.chebyshev_basis(x, w, tables, 2, "cpu_kernel"), x)
    xb, kb, bb = x.astype(jnp.bfloat16), kern.astype(jnp.bfloat16), bias.astype(jnp.bfloat16)
    assert "sgf_cheb" not in hlo(layer, xb, kb, bb)
    learned = lambda x, w: graph_ops.chebyshev_basis(x, w, tables, 2)
    assert "sgf_cheb" not in hlo(learned, x, jnp.asarray(w))
    np.testing.assert_allclose(jax.jit(learned)(x, jnp.asarray(w)), learned(x, w), rtol=1e-5, atol=1e-5)


def test_bad_chebyshev_calls_are_refused():
    tables, w = asymmetric_graph(30)
    x = jnp.ones((1, tables.num_nodes, 4))
    if cpu_kernels.usable(jnp.float32):
        with pytest.raises(ValueError, match="'cpu_kernel' needs float32"):
            graph_ops.chebyshev_basis(x.astype(jnp.bfloat16), w, tables, 2, "cpu_kernel")
    with pytest.raises(ValueError, match="unknown graph propagation impl"):
        graph_ops.chebyshev_basis(x, w, tables, 2, "nope")
    with pytest.raises(ValueError, match=r"kernel must be \(k \+ 1 = 3, F = 4, O\)"):
        graph_ops.chebyshev_layer(x, jnp.ones((2, 4, 4)), jnp.zeros((4,)), w, tables, 2)
    with pytest.raises(ValueError, match="last axis"):
        graph_ops.chebyshev_sum(jnp.ones((1, tables.num_nodes, 7)), w, tables, 2)
    with pytest.raises(ValueError, match="GraFormerConfig.graph_impl"):
        GraFormerConfig(graph_impl="sparse")
