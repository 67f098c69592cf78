"""HandObjectNet: PoseNet -> VoxelNet -> ShapeGraFormer (paper Fig. 2), with two training stages.

stage 'pose': PoseNet only (trained alone).
stage 'shape': PoseNet frozen (stop_gradient on its heatmaps, BatchNorm in eval mode); VoxelNet +
  ShapeGraFormer (+ refinement) trained. VoxelNet sees V_D at g (+) the predicted heatmaps, or the
  ground-truth ones (batch 'hm_hand' / 'hm_obj') when cfg.gt_heatmaps is on and train is True.

Use (Linen; variables = {'params', 'batch_stats'}):
    model = HandObjectNet(cfg, hand_template, hand_faces, obj_template, obj_faces, regressor21)
    variables = init(model, rng, batch)
    out, batch_stats = apply(model, variables, batch, train=True, stage='shape', rng=key)
    pred = make_infer(model)(variables, vd_pose, vd_shape)
batch: the device batch of data.device.expand_batch ('vd_pose' (B,G,G,G,1), 'vd_shape'
(B,g,g,g,1) float32; optional 'hm_hand' (B,g,g,g,21), 'hm_obj' (B,g,g,g,8)).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry.heatmaps import decode
from sgf_jax.models.posenet import PoseNet, PoseNetConfig
from sgf_jax.models.shape_graformer import ShapeGraFormer, ShapeGraFormerConfig
from sgf_jax.models.voxelnet import VoxelNet, VoxelNetConfig

STAGES = ("pose", "shape")


@dataclasses.dataclass(frozen=True)
class HandObjectNetConfig:
    """The three networks' settings; grids must agree: posenet.grid = 2 voxelnet.grid = 2 shape.grid."""
    posenet: PoseNetConfig = PoseNetConfig()
    voxelnet: VoxelNetConfig = VoxelNetConfig()
    shape: ShapeGraFormerConfig = ShapeGraFormerConfig()
    gt_heatmaps: bool = False

    def __post_init__(self):
        g = self.posenet.grid // 2
        if self.voxelnet.grid != g or self.shape.grid != g:
            raise ValueError(f"HandObjectNetConfig: posenet.grid={self.posenet.grid} needs "
                             f"voxelnet.grid = shape.grid = {g}, got {self.voxelnet.grid}, {self.shape.grid}")
        want = 1 + self.posenet.num_hand + self.posenet.num_obj
        if self.voxelnet.in_channels != want:
            raise ValueError(f"HandObjectNetConfig: voxelnet.in_channels must be 1 + {self.posenet.num_hand}"
                             f" + {self.posenet.num_obj} = {want}, got {self.voxelnet.in_channels}")


def joint_regressor_21(joint_regressor16, tip_vertex_ids) -> np.ndarray:
    """(16, V) MANO-order joint regressor + 5 tip vertex ids (thumb..little) -> (21, V) canonical."""
    from sgf_jax.hands.joints import CANONICAL_TIP_SLOTS, MANO16_CANONICAL_SLOT
    r16 = np.asarray(joint_regressor16, np.float32)
    if r16.ndim != 2 or r16.shape[0] != 16 or len(tip_vertex_ids) != 5:
        raise ValueError(f"expected a (16, V) regressor and 5 tip ids, got {r16.shape}, {len(tip_vertex_ids)}")
    r21 = np.zeros((21, r16.shape[1]), np.float32)
    r21[MANO16_CANONICAL_SLOT] = r16
    r21[CANONICAL_TIP_SLOTS, np.asarray(tip_vertex_ids)] = 1.0
    return r21


class HandObjectNet(nn.Module):
    """__call__(batch, train, stage) -> dict:
    'hm_hand' (B,g,g,g,21), 'hm_obj' (B,g,g,g,8); stage 'shape' adds 'voxel_logits' (B,g,g,g,2)
    and the ShapeGraFormer keys ('hand_verts', 'obj_verts', '*_refined'), cube frame.
    hand_joint_regressor: optional (21, Vh) canonical joints-from-vertices (see joint_regressor_21).
    """
    cfg: HandObjectNetConfig
    hand_template: Any
    hand_faces: Any
    obj_template: Any = None
    obj_faces: Any = None
    hand_joint_regressor: Any = None

    def setup(self):
        self.posenet = PoseNet(self.cfg.posenet)
        self.voxelnet = VoxelNet(self.cfg.voxelnet)
        self.sgf = ShapeGraFormer(self.cfg.shape, self.hand_template, self.hand_faces,
                                  self.obj_template, self.obj_faces)

    def __call__(self, batch, train: bool = False, stage: str = "shape"):
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        hm_hand, hm_obj = self.posenet(batch["vd_pose"], train=train and stage == "pose")
        if stage == "pose":
            return {"hm_hand": hm_hand, "hm_obj": hm_obj}
        hm_hand, hm_obj = jax.lax.stop_gradient(hm_hand), jax.lax.stop_gradient(hm_obj)  # frozen
        out = {"hm_hand": hm_hand, "hm_obj": hm_obj}
        if self.cfg.gt_heatmaps and train:
            if "hm_hand" not in batch or "hm_obj" not in batch:
                raise ValueError("gt_heatmaps is on: the batch needs 'hm_hand' and 'hm_obj'")
            hm_hand, hm_obj = batch["hm_hand"], batch["hm_obj"]
        vd = batch["vd_shape"]
        x = jnp.concatenate([vd.astype(hm_hand.dtype), hm_hand, hm_obj], axis=-1)  # (B, g, g, g, 30)
        logits, f_v = self.voxelnet(x, train=train)
        out["voxel_logits"] = logits
        out.update(self.sgf(f_v, logits, vd, train=train))
        return out

    def infer_pose(self, vd_pose):
        """PoseNet alone (a checkpoint of a train.stages=pose run), eval mode, cube frame:
        'hand_joints_posenet' (B,21,3) and 'obj_corners' (B,8,3) decoded from the heatmaps."""
        out = self({"vd_pose": vd_pose}, train=False, stage="pose")
        return {"hand_joints_posenet": decode(out["hm_hand"]), "obj_corners": decode(out["hm_obj"])}

    def infer(self, vd_pose, vd_shape):
        """Eval-mode prediction, cube frame: 'hand_verts' (B,Vh,3) and 'obj_verts' (B,Vo,3) (refined
        when refinement is on), 'hand_joints' (B,21,3) from the mesh (when a regressor is given),
        'hand_joints_posenet' (B,21,3) and 'obj_corners' (B,8,3) decoded from the heatmaps."""
        out = self({"vd_pose": vd_pose, "vd_shape": vd_shape}, train=False, stage="shape")
        suffix = "_refined" if self.cfg.shape.refine else ""
        pred = {"hand_verts": out["hand_verts" + suffix],
                "hand_joints_posenet": decode(out["hm_hand"]),
                "obj_corners": decode(out["hm_obj"])}
        if not self.cfg.shape.hand_only:
            pred["obj_verts"] = out["obj_verts" + suffix]
        if self.hand_joint_regressor is not None:
            r = jnp.asarray(self.hand_joint_regressor, jnp.float32)  # (21, Vh)
            pred["hand_joints"] = jnp.einsum("jv,bvc->bjc", r, pred["hand_verts"])
        return pred


def init(model: HandObjectNet, rng, batch) -> dict:
    """Variables {'params', 'batch_stats'} of every network (runs the 'shape' path in eval mode)."""
    p, d = jax.random.split(rng)
    return model.init({"params": p, "dropout": d}, batch, train=False, stage="shape")


def apply(model: HandObjectNet, variables, batch, *, train: bool, stage: str, rng=None):
    """-> (outputs dict, new batch_stats). In train mode `rng` (dropout) is required."""
    if not train:
        return model.apply(variables, batch, train=False, stage=stage), variables.get("batch_stats", {})
    if rng is None:
        raise ValueError("apply(train=True) needs an rng for dropout")
    out, updates = model.apply(variables, batch, train=True, stage=stage, rngs={"dropout": rng},
                               mutable=["batch_stats"])
    return out, updates["batch_stats"]


def make_infer(model: HandObjectNet):
    """The pure inference function infer(variables, vd_pose (B,G,G,G,1), vd_shape (B,g,g,g,1)) -> dict."""
    def infer(variables, vd_pose, vd_shape):
        return model.apply(variables, vd_pose, vd_shape, method=HandObjectNet.infer)
    return infer


def trainable_mask(params, stage: str):
    """Pytree of bools over `params`: True where a leaf is trained in `stage` (for optax.masked /
    multi_transform): 'pose' -> PoseNet only; 'shape' -> everything but PoseNet."""
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    return {k: jax.tree.map(lambda _: (k == "posenet") == (stage == "pose"), v) for k, v in params.items()}
