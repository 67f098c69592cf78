"""GraFormer: paper-size parameter count, tiny forward/backward, equivariance, LayerNorm."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.graph import MeshGraph, mesh_graph
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models.graformer import GraFormer, GraFormerConfig, LayerNorm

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
    assert all(bool(jnp.isfinite(a).all()) for a in jax.tree.leaves(grads))
    assert sum(float(jnp.abs(a).sum()) for a in jax.tree.leaves(grads)) > 0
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
