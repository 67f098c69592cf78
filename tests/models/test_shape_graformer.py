"""ShapeGraFormer: node-feature size, ablation switches build and run, template independence."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models.graformer import GraFormerConfig
from sgf_jax.models.shape_graformer import ShapeGraFormer, ShapeGraFormerConfig

HAND_V, HAND_F = icosphere(1)  # 42-vertex stand-in hand: nothing may assume 778
OBJ_V, OBJ_F = icosphere(1)
TINY = ShapeGraFormerConfig(grid=8, fv_reduce=2, fv_features=8, shape_features=4, shape_width=2,
                            graformer=GraFormerConfig(hidden=8, num_layers=1, num_heads=2),
                            conv_impl="xla")


def inputs(b=2, g=8, c=5):
    k = jax.random.split(jax.random.PRNGKey(3), 3)
    return (jax.random.normal(k[0], (b, g // 4, g // 4, g // 4, c)),
            jax.random.normal(k[1], (b, g, g, g, 2)),
            (jax.random.uniform(k[2], (b, g, g, g, 1)) > 0.7).astype(jnp.float32))


def test_paper_node_features_and_shapes():
    cfg = ShapeGraFormerConfig()
    assert cfg.node_features == 1715 and cfg.graformer_cfg.in_features == 1715
    assert dataclasses.replace(cfg, use_vd=False).node_features == 384
    hand_v = np.random.default_rng(0).normal(size=(778, 3)) * 50  # mm-scale template
    model = ShapeGraFormer(cfg, hand_v, HAND_F[:10], *icosphere(4))
    x = inputs(1, 44, 112)
    out = jax.eval_shape(lambda *a: model.init_with_output(jax.random.PRNGKey(0), *a)[0], *x)
    assert out["hand_verts"].shape == (1, 778, 3) and out["obj_verts"].shape == (1, 2562, 3)
    assert out["obj_verts_refined"].shape == (1, 2562, 3)


SWITCHES = [{}, {"use_vd": False}, {"use_fv": False}, {"use_voxel_shape": False},
            {"use_gcn": False}, {"use_transformer": False}, {"hand_only": True}, {"refine": False},
            {"hand_only": True, "refine": False}]


@pytest.mark.parametrize("switch", SWITCHES, ids=lambda s: ",".join(s) or "full")
def test_ablation_switches_build(switch):
    cfg = dataclasses.replace(TINY, **switch)
    model = ShapeGraFormer(cfg, HAND_V, HAND_F, OBJ_V, OBJ_F)
    x = inputs()
    v = jax.eval_shape(lambda *a: model.init(jax.random.PRNGKey(0), *a), *x)
    out = jax.eval_shape(lambda v, *a: model.apply(v, *a), v, *x)
    want = {"hand_verts"} | (set() if cfg.hand_only else {"obj_verts"})
    if cfg.refine:
        want |= {k + "_refined" for k in want}
    assert set(out) == want
    names = set(v["params"])
    assert ("hand_features" in names) and (("object_graformer" in names) != cfg.hand_only)
    assert ("refine_graformer" in names) == cfg.refine


@pytest.mark.parametrize("switch", [{}, {"use_gcn": False, "use_transformer": False,
                                         "use_vd": False, "hand_only": True}], ids=["full", "reduced"])
def test_runs_with_finite_gradients(switch):
    cfg = dataclasses.replace(TINY, **switch)
    model = ShapeGraFormer(cfg, HAND_V * 90.0, HAND_F, OBJ_V, OBJ_F)
    x = inputs()

    @jax.jit
    def run(*x):
        v = model.init(jax.random.PRNGKey(0), *x)

        def loss(p):
            out, _ = model.apply({"params": p, "batch_stats": v.get("batch_stats", {})}, *x, train=True,
                                 rngs={"dropout": jax.random.PRNGKey(1)}, mutable=["batch_stats"])
            return sum(jnp.sum(o ** 2) for o in out.values()), out
        return jax.grad(loss, has_aux=True)(v["params"])

    grads, out = run(*x)
    assert out["hand_verts"].shape == (2, len(HAND_V), 3)
    assert all(bool(np.isfinite(o).all()) for o in out.values())
    assert all(bool(np.isfinite(g).all()) for g in jax.tree.leaves(grads))


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match="at least one of use_vd"):
        dataclasses.replace(TINY, use_vd=False, use_fv=False, use_voxel_shape=False)
    model = ShapeGraFormer(TINY, HAND_V, HAND_F)
    with pytest.raises(ValueError, match="obj_template and obj_faces"):
        jax.eval_shape(lambda *a: model.init(jax.random.PRNGKey(0), *a), *inputs())


def test_refine_embedding_parameters_are_nn_dense_ones():
    """DenseParams (the refinement embedding, applied as a NodeSum factor) creates the parameters
    nn.Dense would, with the same values from the same rng: checkpoints and runs carry over."""
    import flax.linen as nn
    from sgf_jax.models.shape_graformer import DenseParams

    class Old(nn.Module):
        @nn.compact
        def __call__(self, x):
            return nn.Dense(20, name="refine_embed")(x)

    class New(nn.Module):
        @nn.compact
        def __call__(self, x):
            k, b = DenseParams(20, name="refine_embed")(x.shape[-1])
            return x @ k + b

    x = jnp.ones((2, 5, 3))
    old, new = Old().init(jax.random.PRNGKey(4), x), New().init(jax.random.PRNGKey(4), x)
    assert jax.tree.structure(old) == jax.tree.structure(new)
    for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(New().apply(new, x), Old().apply(old, x), rtol=1e-6)
