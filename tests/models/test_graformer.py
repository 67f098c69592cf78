"""GraFormer: paper-size parameter count, tiny forward/backward, equivariance, LayerNorm."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.graph import MeshGraph, mesh_graph
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models.graformer import (Dropout, GraFormer, GraFormerConfig, LayerNorm, attention_core,
                                      mask_bits)

TINY = GraFormerConfig(in_features=6, hidden=16, num_layers=1, num_heads=2)


def count(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def ico_graph(level):
    v, f = icosphere(level)
    return mesh_graph(f, len(v))


def test_paper_size_parameter_count():
    g = ico_graph(4)
    shapes = jax.eval_shape(lambda: GraFormer(GraFormerConfig(), g).init(
        jax.random.PRNGKey(0), jnp.zeros((1, g.num_nodes, 1715))))
    n = count(shapes["params"])
    assert n == 1_815_043  # SPEC 4: about 1.82 M
    out = jax.eval_shape(lambda v: GraFormer(GraFormerConfig(), g).apply(
        v, jnp.zeros((2, g.num_nodes, 1715))), shapes)
    assert out.shape == (2, 2562, 3)


@pytest.mark.parametrize("cfg", [
    dataclasses.replace(TINY, graphnet_adjacency="learned", num_layers=2),
    dataclasses.replace(TINY, use_gcn=False, use_transformer=False),
], ids=["learned_adjacency", "no_gcn_no_transformer"])
def test_tiny_forward_backward_finite(cfg):
    g = ico_graph(1)
    model = GraFormer(cfg, g)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, g.num_nodes, cfg.in_features))

    @jax.jit
    def run(x):
        v = model.init(jax.random.PRNGKey(0), x)
        loss = lambda p: jnp.sum(model.apply(p, x, train=True, rngs={"dropout": jax.random.PRNGKey(2)}) ** 2)
        return model.apply(v, x), jax.grad(loss)(v)

    y, grads = run(x)
    assert y.shape == (2, g.num_nodes, 3)
    assert all(bool(np.isfinite(a).all()) for a in jax.tree.leaves(grads))
    assert sum(float(np.abs(a).sum()) for a in jax.tree.leaves(grads)) > 0
    if cfg.graphnet_adjacency == "learned":
        assert float(jnp.abs(grads["params"]["attention0"]["graphnet"]["adjacency"]).sum()) > 0


def test_permuting_nodes_with_the_graph_permutes_the_output():
    g = ico_graph(1)
    cfg = dataclasses.replace(TINY, graphnet_adjacency="learned")
    perm = np.random.default_rng(0).permutation(g.num_nodes)
    inv = np.argsort(perm)  # new node i = old node perm[i]; old node j -> new inv[j]
    gp = MeshGraph(inv[g.senders].astype(np.int32), inv[g.receivers].astype(np.int32), g.weights,
                   g.num_nodes)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, g.num_nodes, cfg.in_features))
    variables = GraFormer(cfg, g).init(jax.random.PRNGKey(0), x)
    # perturb the per-edge adjacency so it is not the identity (edge order is shared by gp)
    variables = jax.tree_util.tree_map_with_path(
        lambda path, a: a + 0.3 * jnp.sin(jnp.arange(a.size).reshape(a.shape))
        if "adjacency" in jax.tree_util.keystr(path) else a, variables)
    y = GraFormer(cfg, g).apply(variables, x)
    yp = GraFormer(cfg, gp).apply(variables, x[:, perm])
    np.testing.assert_allclose(yp, y[:, perm], atol=1e-5)


def test_layernorm_is_the_official_one():
    x = np.random.default_rng(0).normal(size=(3, 5, 8)).astype(np.float32) * 3 + 1
    y = LayerNorm().apply({"params": {"scale": np.ones(8), "bias": np.zeros(8)}}, x)
    ref = (x - x.mean(-1, keepdims=True)) / (x.std(-1, ddof=1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(y, ref, atol=1e-5)


def test_bad_input_shape_and_settings():
    g = ico_graph(1)
    with pytest.raises(ValueError, match="GraFormer expects"):
        GraFormer(TINY, g).init(jax.random.PRNGKey(0), jnp.zeros((1, g.num_nodes + 1, 6)))
    with pytest.raises(ValueError, match="graphnet_adjacency"):
        GraFormerConfig(graphnet_adjacency="dense")


def _qkv(shape, seed=0):
    return [jax.random.normal(k, shape) for k in jax.random.split(jax.random.PRNGKey(seed), 3)]


def test_blocked_attention_equals_unblocked_values_and_gradients():
    q, k, v = _qkv((2, 2, 37, 8))  # 37 rows: blocks of 8 with a zero-padded last block
    loss = lambda block: (lambda q, k, v: jnp.sum(jnp.sin(attention_core(q, k, v, block=block, impl="xla"))))
    ref = attention_core(q, k, v, impl="xla")
    ref_softmax = jnp.einsum("bhqk,bhkc->bhqc", jax.nn.softmax(
        jnp.einsum("bhqc,bhkc->bhqk", q, k) / np.sqrt(8), axis=-1), v)
    np.testing.assert_allclose(ref, ref_softmax, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(attention_core(q, k, v, block=8, impl="xla"), ref, rtol=1e-5, atol=1e-6)
    g0 = jax.jit(jax.grad(loss(0), argnums=(0, 1, 2)))(q, k, v)
    g1 = jax.jit(jax.grad(loss(8), argnums=(0, 1, 2)))(q, k, v)
    for a, b in zip(g0, g1):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)


def test_mask_bits_are_uniform_independent_and_a_function_of_the_key():
    """The counter-based dropout bits: uniform 16-bit values (the rate exact in expectation), no
    correlation between neighbouring elements, bits or keys; the same bits for the same key."""
    key = jax.random.PRNGKey(3)
    bits = np.asarray(mask_bits(key, (4, 512, 512)), np.int64).ravel()  # 2^20 values
    assert mask_bits(key, (4, 512, 512)).dtype == jnp.uint16
    np.testing.assert_array_equal(np.asarray(mask_bits(key, (4, 512, 512)), np.int64).ravel(), bits)
    u = (bits + 0.5) / 65536
    assert abs(u.mean() - 0.5) < 2e-3 and abs(u.var() - 1 / 12) < 1e-3
    for rate in (0.1, 0.25):  # the fraction dropped: binomial sd ~4e-4 at 2^20
        assert abs(np.mean(bits < round(rate * 65536)) - rate) < 2e-3
    for b in range(16):  # every bit balanced
        assert abs(np.mean((bits >> b) & 1) - 0.5) < 3e-3
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 5e-3  # neighbours (the counter's step)
    assert abs(np.corrcoef(u[:-512], u[512:])[0, 1]) < 5e-3  # rows apart
    other = (np.asarray(mask_bits(jax.random.fold_in(key, 1), (4, 512, 512)), np.int64).ravel() + 0.5) / 65536
    assert abs(np.corrcoef(u, other)[0, 1]) < 5e-3 and np.mean(bits == (other * 65536 - 0.5)) < 1e-3
    with pytest.raises(ValueError, match="32-bit"):
        jax.eval_shape(lambda k: mask_bits(k, (1 << 16, 1 << 16)), key)


def test_blocked_attention_dropout_is_per_block_redrawable_and_unbiased():
    q, k, v = _qkv((2, 2, 32, 8), seed=1)
    key = jax.random.PRNGKey(7)
    blocked = lambda q, k, v: attention_core(q, k, v, dropout=0.25, key=key, block=8, impl="xla")

    def by_hand(q, k, v):  # each block as an unblocked call with the block's key
        return jnp.concatenate([attention_core(q[:, :, 8 * i:8 * (i + 1)], k, v, dropout=0.25,
                                               key=jax.random.fold_in(key, i), impl="xla") for i in range(4)], 2)

    np.testing.assert_allclose(blocked(q, k, v), by_hand(q, k, v), rtol=1e-5, atol=1e-6)
    loss = lambda f: (lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v))))
    for a, b in zip(jax.grad(loss(by_hand), argnums=(0, 1, 2))(q, k, v),
                    jax.jit(jax.grad(loss(blocked), argnums=(0, 1, 2)))(q, k, v)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    # with v = 1 each output is the sum of the kept, rescaled probabilities: 1 on average
    rows = attention_core(*_qkv((4, 4, 256, 8), seed=2)[:2], jnp.ones((4, 4, 256, 8)), dropout=0.25,
                          key=key, block=64, impl="xla")[..., 0]
    assert abs(float(rows.mean()) - 1.0) < 0.02 and float(rows.std()) > 0.05
    with pytest.raises(ValueError, match="needs a PRNG key"):
        attention_core(q, k, v, dropout=0.1)


def test_activation_dropout_keeps_one_minus_rate_rescaled_and_is_identity_in_eval():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 942, 64)) + 3.0  # no exact zeros
    drop = lambda rate, key: Dropout(rate).apply({}, x, False, rngs={"dropout": key})
    for rate in (0.1, 0.25):
        y = np.asarray(drop(rate, jax.random.PRNGKey(1)))
        kept = y != 0
        assert abs(1.0 - kept.mean() - rate) < 0.005  # 241k elements: sd of the rate ~0.0009
        exact = round(rate * 2 ** 16) / 2 ** 16  # the rate on 16-bit integers
        np.testing.assert_allclose(y[kept], np.asarray(x)[kept] / (1.0 - exact), rtol=1e-6)
        assert abs(float(y.mean() / x.mean()) - 1.0) < 0.01  # unbiased
    a, b = drop(0.25, jax.random.PRNGKey(1)), drop(0.25, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a, drop(0.25, jax.random.PRNGKey(1)))  # same key, same mask
    assert 0.5 < float(jnp.mean((a != 0) == (b != 0))) < 0.7  # independent masks agree ~0.625
    np.testing.assert_array_equal(Dropout(0.25).apply({}, x, True), x)  # eval: identity
    np.testing.assert_array_equal(drop(0.0, jax.random.PRNGKey(1)), x)
    with pytest.raises(Exception, match="dropout"):  # training needs the 'dropout' rng stream
        Dropout(0.25).apply({}, x, False)


def test_graformer_blocked_attention_matches_unblocked():
    g = ico_graph(2)  # 162 nodes; block 64 -> 3 blocks
    cfg = dataclasses.replace(TINY, num_layers=2, attention_block=0, attention_impl="xla")
    x = jax.random.normal(jax.random.PRNGKey(1), (2, g.num_nodes, cfg.in_features))
    plain, blocked = GraFormer(cfg, g), GraFormer(dataclasses.replace(cfg, attention_block=64), g)
    variables = plain.init(jax.random.PRNGKey(0), x)
    loss = lambda m: (lambda v: jnp.sum(jnp.sin(m.apply(v, x))))
    (l0, g0), (l1, g1) = (jax.jit(jax.value_and_grad(loss(m)))(variables) for m in (plain, blocked))
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    scale = max(float(np.abs(a).max()) for a in jax.tree.leaves(g0))  # some leaves are ~0 (noise)
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * scale)
    # training mode (dropout) runs blocked and gives finite, non-zero attention gradients
    train = lambda v: jnp.sum(blocked.apply(v, x, train=True, rngs={"dropout": jax.random.PRNGKey(3)}) ** 2)
    gt = jax.jit(jax.grad(train))(variables)
    att = gt["params"]["attention0"]["attention"]["query"]["kernel"]
    assert bool(jnp.isfinite(att).all()) and float(jnp.abs(att).sum()) > 0


def _node_sum(rng, b, counts, f, coords):
    from sgf_jax.models.graformer import NodeSum
    n = sum(counts)
    k = jax.random.split(rng, 5)
    if coords:
        return NodeSum(jax.random.normal(k[0], (b, len(counts), f)), counts,
                       coords=jax.random.normal(k[1], (b, n, 3)),
                       coords_kernel=jax.random.normal(k[2], (3, f)),
                       coords_bias=jax.random.normal(k[3], (f,)))
    return NodeSum(jax.random.normal(k[0], (b, len(counts), f)), counts,
                   node=jax.random.normal(k[4], (n, f)))


@pytest.mark.parametrize("cfg,counts,coords", [
    (dataclasses.replace(TINY, in_features=40), (42,), False),        # Cin > hidden: projected
    (dataclasses.replace(TINY, in_features=40), (30, 12), True),      # two parts + Dense(coords)
    (dataclasses.replace(TINY, in_features=6), (42,), False),         # Cin <= hidden: built
    (dataclasses.replace(TINY, in_features=40, use_gcn=False), (30, 12), True),
], ids=["project", "project_two_parts_coords", "basis", "no_gcn"])
def test_graformer_on_node_sum_equals_on_its_dense_features(cfg, counts, coords):
    """ShapeGraFormer's node features enter as a NodeSum (shared vector per part + per-node
    embedding) that the input ChebConv projects factor by factor: same values, parameter
    gradients and factor gradients as the GraFormer on the built (B, N, F) features."""
    g = ico_graph(1)  # 42 nodes
    x = _node_sum(jax.random.PRNGKey(1), 2, counts, cfg.in_features, coords)
    model = GraFormer(cfg, g)
    v = model.init(jax.random.PRNGKey(0), x.dense())

    def loss(p, factors, as_sum):
        xs = dataclasses.replace(x, **factors)
        y = model.apply({"params": p}, xs if as_sum else xs.dense())
        return jnp.sum(jnp.sin(3.0 * y)), y

    factors = {k: getattr(x, k) for k in ("shared", "node", "coords_kernel", "coords_bias")
               if getattr(x, k) is not None}
    (_, y_sum), (gp_sum, gf_sum) = jax.value_and_grad(loss, (0, 1), has_aux=True)(v["params"], factors, True)
    (_, y_ref), (gp_ref, gf_ref) = jax.value_and_grad(loss, (0, 1), has_aux=True)(v["params"], factors, False)
    np.testing.assert_allclose(y_sum, y_ref, rtol=1e-5, atol=1e-5)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path((gp_sum, gf_sum)),
                            jax.tree.leaves((gp_ref, gf_ref))):
        if "key" in jax.tree_util.keystr(path) and "bias" in jax.tree_util.keystr(path):
            continue  # the attention's key bias has gradient 0 (softmax shift): round-off only
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(np.abs(b).max() + 1e-3),
                                   err_msg=jax.tree_util.keystr(path))


def test_node_sum_checks_its_factors():
    from sgf_jax.models.graformer import NodeSum
    with pytest.raises(ValueError, match="shared must be"):
        NodeSum(jnp.zeros((2, 3, 4)), (5, 6))
    with pytest.raises(ValueError, match="go together"):
        NodeSum(jnp.zeros((2, 1, 4)), (5,), coords=jnp.zeros((2, 5, 3)))
    x = NodeSum(jnp.ones((2, 2, 4)), (3, 1), node=jnp.arange(16.0).reshape(4, 4))
    assert x.shape == (2, 4, 4)
    np.testing.assert_array_equal(x.dense()[1], 1.0 + np.arange(16.0).reshape(4, 4))
