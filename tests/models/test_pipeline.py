"""HandObjectNet: both stages under jit (PoseNet frozen in 'shape'), infer, trainable_mask."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models import pipeline
from sgf_jax.models.graformer import GraFormerConfig
from sgf_jax.models.pipeline import HandObjectNet, HandObjectNetConfig
from sgf_jax.models.posenet import PoseNetConfig
from sgf_jax.models.shape_graformer import ShapeGraFormerConfig
from sgf_jax.models.voxelnet import VoxelNetConfig

HV, HF = icosphere(1)
OV, OF = icosphere(1)
CFG = HandObjectNetConfig(
    posenet=PoseNetConfig(grid=8, width=0.25, conv_impl="xla"),
    voxelnet=VoxelNetConfig(grid=4, width=0.25, conv_impl="xla"),
    shape=ShapeGraFormerConfig(grid=4, fv_reduce=2, fv_features=8, shape_features=4, shape_width=2,
                               graformer=GraFormerConfig(hidden=8, num_layers=1, num_heads=2),
                               conv_impl="xla"))


def batch(b=2):
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    return {"vd_pose": (jax.random.uniform(k1, (b, 8, 8, 8, 1)) > 0.7).astype(jnp.float32),
            "vd_shape": (jax.random.uniform(k2, (b, 4, 4, 4, 1)) > 0.7).astype(jnp.float32),
            "hm_hand": jnp.zeros((b, 4, 4, 4, 21)), "hm_obj": jnp.zeros((b, 4, 4, 4, 8))}


def test_two_stages_and_infer():
    reg = np.zeros((21, len(HV)), np.float32)
    reg[np.arange(21), np.arange(21)] = 1.0
    model = HandObjectNet(CFG, HV, HF, OV, OF, reg)
    b = batch()

    @jax.jit
    def run(b):
        v = pipeline.init(model, jax.random.PRNGKey(0), b)
        def loss(p):
            out, stats = pipeline.apply(model, {"params": p, "batch_stats": v["batch_stats"]}, b,
                                        train=True, stage="shape", rng=jax.random.PRNGKey(1))
            keys = ("hand_verts_refined", "obj_verts", "voxel_logits")
            return sum(jnp.sum(out[k] ** 2) for k in keys), (out, stats)
        return v, jax.grad(loss, has_aux=True)(v["params"]), pipeline.make_infer(model)(
            v, b["vd_pose"], b["vd_shape"])

    v, (g_shape, (out_shape, stats_shape)), pred = run(b)
    assert set(v["params"]) == {"posenet", "voxelnet", "sgf"}
    out_pose, stats_pose = jax.eval_shape(lambda v: pipeline.apply(
        model, v, b, train=True, stage="pose", rng=jax.random.PRNGKey(1)), v)
    assert set(out_pose) == {"hm_hand", "hm_obj"}  # stage 'pose' runs PoseNet alone
    assert out_shape["voxel_logits"].shape == (2, 4, 4, 4, 2)
    nonzero = lambda t: sum(float(np.abs(a).sum()) for a in jax.tree.leaves(t)) > 0
    assert not nonzero(g_shape["posenet"])  # frozen
    assert nonzero(g_shape["voxelnet"]) and nonzero(g_shape["sgf"])
    # stage 'shape' leaves PoseNet's running statistics alone (eval-mode BatchNorm)
    for a, c in zip(jax.tree.leaves(stats_shape["posenet"]), jax.tree.leaves(v["batch_stats"]["posenet"])):
        np.testing.assert_array_equal(a, c)
    assert all(bool(np.isfinite(x).all()) for x in jax.tree.leaves(g_shape))
    assert pred["hand_verts"].shape == (2, len(HV), 3) and pred["obj_verts"].shape == (2, len(OV), 3)
    assert pred["hand_joints"].shape == pred["hand_joints_posenet"].shape == (2, 21, 3)
    assert pred["obj_corners"].shape == (2, 8, 3)
    np.testing.assert_allclose(pred["hand_joints"], pred["hand_verts"][:, :21], atol=1e-6)
    mask = pipeline.trainable_mask(v["params"], "shape")
    assert not any(jax.tree.leaves(mask["posenet"])) and all(jax.tree.leaves(mask["sgf"]))


def test_joint_regressor_21_places_tips_and_joints():
    r16 = np.random.default_rng(0).uniform(size=(16, 50)).astype(np.float32)
    r21 = pipeline.joint_regressor_21(r16, [10, 11, 12, 13, 14])
    from sgf_jax.hands.joints import CANONICAL_TIP_SLOTS, MANO16_CANONICAL_SLOT
    np.testing.assert_array_equal(r21[MANO16_CANONICAL_SLOT], r16)
    np.testing.assert_array_equal(r21[CANONICAL_TIP_SLOTS].argmax(1), [10, 11, 12, 13, 14])


def test_config_errors():
    with pytest.raises(ValueError, match="voxelnet.grid"):
        HandObjectNetConfig(posenet=PoseNetConfig(grid=16), voxelnet=VoxelNetConfig(grid=4),
                            shape=ShapeGraFormerConfig(grid=4))
    with pytest.raises(ValueError, match="stage must be"):
        pipeline.trainable_mask({}, "both")
