"""ShapeGraFormer (paper Sec. III-E, SPEC 4): voxel features -> hand and object mesh vertices.

Per part (hand / object), a feature extractor builds one vector shared by all nodes of its graph:
  F_V (B, g/4, g/4, g/4, C) -> 1^3 conv (fv_reduce) -> flatten -> MLP -> fv_features (256)
  sigmoid(VoxelNet logit of the part) (B, g, g, g, 1) -> small 3D CNN -> shape_features (128)
  V_D at g (B, g, g, g, 1) -> max-pool 4 -> flatten ((g/4)^3 = 1331 at 44^3)
concatenated to node_features (1715 at the paper size). A positional embedding (a learned Dense of
each template vertex, template centred and scaled to unit radius) is added per node; a GraFormer
over the part's mesh graph maps the nodes to vertices (cube frame). The refinement GraFormer runs
over the union graph (hand nodes first) with the same shared vectors and a second positional
embedding of the first-stage vertex predictions. Switches: use_vd, use_fv, use_voxel_shape (the
node-feature ablations), use_gcn, use_transformer (GraFormer ablations), hand_only, refine.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry.graph import mesh_graph, union
from sgf_jax.models.common import compute_dtype
from sgf_jax.models.graformer import GraFormer, GraFormerConfig, NodeSum
from sgf_jax.models.layers import BasicBlock, max_pool


@dataclasses.dataclass(frozen=True)
class ShapeGraFormerConfig:
    """grid: VoxelNet grid g (divisible by 4). fv_reduce: channels of the 1^3 conv that shrinks
    F_V before its MLP (our choice: the paper gives only "an MLP"). shape_width: base width of the
    voxel-shape CNN. graformer: settings shared by all GraFormers (in/out sizes are derived).
    refine_stop_gradient: stop gradients from the refinement into the first-stage vertices.
    node_sum: pass the node features (shared vector + positional embedding) to the GraFormers as a
    graformer.NodeSum, projected factor by factor by their input ChebConv, never built as
    (B, V, node_features); False builds them (the same values; the baseline of
    benchmarks/node_sum.py)."""
    grid: int = 44
    fv_reduce: int = 8
    fv_features: int = 256
    shape_features: int = 128
    shape_width: int = 8
    graformer: GraFormerConfig = GraFormerConfig()
    use_vd: bool = True
    use_fv: bool = True
    use_voxel_shape: bool = True
    use_gcn: bool = True
    use_transformer: bool = True
    hand_only: bool = False
    refine: bool = True
    refine_stop_gradient: bool = False
    node_sum: bool = True
    dtype: str = "float32"
    conv_impl: str = "auto"

    def __post_init__(self):
        if self.grid % 4 or self.grid <= 0:
            raise ValueError(f"ShapeGraFormerConfig.grid must be a positive multiple of 4, got {self.grid}")
        if not (self.use_vd or self.use_fv or self.use_voxel_shape):
            raise ValueError("ShapeGraFormerConfig: at least one of use_vd, use_fv, use_voxel_shape "
                             "must be on (the nodes need features)")
        compute_dtype(self.dtype)

    @property
    def node_features(self) -> int:
        """Size of the shared node vector (1715 at g = 44 with everything on)."""
        return (self.fv_features * self.use_fv + self.shape_features * self.use_voxel_shape
                + (self.grid // 4) ** 3 * self.use_vd)

    @property
    def graformer_cfg(self) -> GraFormerConfig:
        return dataclasses.replace(self.graformer, in_features=self.node_features, out_features=3,
                                   use_gcn=self.use_gcn, use_transformer=self.use_transformer,
                                   dtype=self.dtype)


def normalized_template(verts) -> np.ndarray:
    """(V, 3) template (any unit) -> centred, max radius 1, float32 (positional-embedding input)."""
    v = np.asarray(verts, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"template vertices must be (V, 3), got {v.shape}")
    v = v - v.mean(0)
    return (v / max(np.linalg.norm(v, axis=1).max(), 1e-12)).astype(np.float32)


class FVEncoder(nn.Module):
    """F_V (B, s, s, s, C) -> (B, features): 1^3 conv + ReLU, flatten, Dense-ReLU-Dense."""
    reduce: int
    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f_v):
        h = nn.relu(nn.Dense(self.reduce, dtype=self.dtype, name="reduce")(f_v.astype(self.dtype)))
        h = h.reshape(h.shape[0], -1)  # (B, s^3 * reduce)
        h = nn.relu(nn.Dense(self.features, dtype=self.dtype, name="fc1")(h))
        return nn.Dense(self.features, dtype=self.dtype, name="fc2")(h)


class ShapeCNN(nn.Module):
    """Voxel shape (B, g, g, g, 1) in [0, 1] -> (B, features): Basic(w,3)-pool-Basic(2w,3)-pool-
    Basic(w,1) at g/4, flatten, Dense."""
    width: int
    features: int
    dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, v, train: bool):
        w, dt = self.width, self.dtype
        h = max_pool(BasicBlock(w, 3, dt, self.impl, name="conv1")(v.astype(dt), train))
        h = max_pool(BasicBlock(2 * w, 3, dt, self.impl, name="conv2")(h, train))
        h = BasicBlock(w, 1, dt, self.impl, name="conv3")(h, train)
        return nn.Dense(self.features, dtype=dt, name="fc")(h.reshape(h.shape[0], -1))


class PartFeatures(nn.Module):
    """The shared node vector of one part: [MLP(F_V), CNN(shape), pool4(V_D)] -> (B, node_features)."""
    cfg: ShapeGraFormerConfig

    @nn.compact
    def __call__(self, f_v, shape, vd, train: bool):
        cfg, dt = self.cfg, compute_dtype(self.cfg.dtype)
        feats = []
        if cfg.use_fv:
            feats.append(FVEncoder(cfg.fv_reduce, cfg.fv_features, dt, name="fv")(f_v))
        if cfg.use_voxel_shape:
            feats.append(ShapeCNN(cfg.shape_width, cfg.shape_features, dt, cfg.conv_impl,
                                  name="shape")(shape, train))
        if cfg.use_vd:
            feats.append(max_pool(vd.astype(dt), 4).reshape(vd.shape[0], -1))  # (B, (g/4)^3)
        return jnp.concatenate(feats, axis=-1)


class DenseParams(nn.Module):
    """The parameters of ``nn.Dense(features)`` on ``in_features`` inputs (same names 'kernel',
    'bias', shapes and initialisers, so the same values from the same rng), returned instead of
    applied: the refinement's positional embedding enters the GraFormer as a NodeSum factor."""
    features: int

    @nn.compact
    def __call__(self, in_features: int):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return kernel, bias


class ShapeGraFormer(nn.Module):
    """(f_v, voxel_logits (B,g,g,g,2), vd_shape (B,g,g,g,1), train) -> dict of (B, V, 3) cube frame.

    Keys: 'hand_verts', 'obj_verts' (absent when hand_only), and with refine
    'hand_verts_refined', 'obj_verts_refined'. Templates: hand (Vh, 3) any unit + faces (Fh, 3),
    object (Vo, 3) + faces; nothing assumes a vertex count.
    """
    cfg: ShapeGraFormerConfig
    hand_template: Any
    hand_faces: Any
    obj_template: Any = None
    obj_faces: Any = None

    def _graphs(self):
        hand = mesh_graph(np.asarray(self.hand_faces), len(self.hand_template))
        if self.cfg.hand_only:
            return hand, None
        if self.obj_template is None or self.obj_faces is None:
            raise ValueError("ShapeGraFormer: obj_template and obj_faces are required unless hand_only")
        return hand, mesh_graph(np.asarray(self.obj_faces), len(self.obj_template))

    @nn.compact
    def __call__(self, f_v, voxel_logits, vd_shape, train: bool = False):
        cfg = self.cfg
        g = cfg.grid
        if voxel_logits.shape[1:] != (g, g, g, 2) or vd_shape.shape[1:] != (g, g, g, 1):
            raise ValueError(f"ShapeGraFormer expects voxel_logits (B,{g},{g},{g},2) and vd_shape "
                             f"(B,{g},{g},{g},1), got {voxel_logits.shape}, {vd_shape.shape}")
        gcfg = cfg.graformer_cfg
        shape = jax.nn.sigmoid(voxel_logits)
        hand_graph, obj_graph = self._graphs()
        parts = [("hand", hand_graph, self.hand_template, 0)]
        if obj_graph is not None:
            parts.append(("object", obj_graph, self.obj_template, 1))
        # Node features = the part's shared vector + a positional embedding per node, passed as
        # a NodeSum: the GraFormers' input ChebConv projects the factors (B + V rows, not B * V).
        out, shared, counts, first = {}, [], [], []
        for name, graph, template, ch in parts:
            feat = PartFeatures(cfg, name=f"{name}_features")(f_v, shape[..., ch:ch + 1], vd_shape, train)
            emb = nn.Dense(gcfg.in_features, name=f"{name}_embed")(
                jnp.asarray(normalized_template(template)))  # (V, F)
            nodes = NodeSum(feat[:, None, :], (graph.num_nodes,), node=emb)
            verts = GraFormer(gcfg, graph, name=f"{name}_graformer")(
                nodes if cfg.node_sum else nodes.dense(), train)
            out["hand_verts" if name == "hand" else "obj_verts"] = verts
            shared.append(feat)
            counts.append(graph.num_nodes)
            first.append(verts)
        if cfg.refine:
            graph = hand_graph if obj_graph is None else union(hand_graph, obj_graph)
            prev = jnp.concatenate(first, axis=1)  # (B, Vh [+ Vo], 3)
            if cfg.refine_stop_gradient:
                prev = jax.lax.stop_gradient(prev)
            kernel, bias = DenseParams(gcfg.in_features, name="refine_embed")(prev.shape[-1])
            nodes = NodeSum(jnp.stack(shared, axis=1), tuple(counts), coords=prev,
                            coords_kernel=kernel, coords_bias=bias)  # shared + Dense(prev)
            refined = GraFormer(gcfg, graph, name="refine_graformer")(
                nodes if cfg.node_sum else nodes.dense(), train)
            vh = hand_graph.num_nodes
            out["hand_verts_refined"] = refined[:, :vh]
            if obj_graph is not None:
                out["obj_verts_refined"] = refined[:, vh:]
        return out
