"""Training losses (paper Sec. III, SPEC 2-4, 6); pure jnp, batch-first, each returns a scalar.

`mask` arguments are optional (B,) weights (e.g. has_hand): a masked mean over the batch,
sum(mask * per_sample) / max(sum(mask), 1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _batch_mean(per_sample, mask=None):
    """(B,) -> scalar mean, masked by optional (B,) weights."""
    if mask is None:
        return jnp.mean(per_sample)
    mask = jnp.asarray(mask, per_sample.dtype)
    return jnp.sum(mask * per_sample) / jnp.maximum(jnp.sum(mask), 1.0)


def heatmap_mse(pred, target, mask=None):
    """Mean squared error of heatmaps (B, g, g, g, K) (V2V's MSELoss: mean over voxels and K)."""
    if pred.shape != target.shape:
        raise ValueError(f"heatmap_mse: pred {pred.shape} != target {target.shape}")
    err = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return _batch_mean(err.reshape(err.shape[0], -1).mean(-1), mask)


def voxel_bce(logits, targets, pos_weight: float = 1.0, mask=None):
    """Binary cross-entropy with logits and a positive-class weight, mean over voxels and channels.

    l = -(pos_weight y log s(x) + (1 - y) log(1 - s(x))), computed stably as
    (1 - y) x + (1 + (pos_weight - 1) y) softplus(-x)  (PyTorch BCEWithLogits(pos_weight)).
    logits, targets: (B, g, g, g, C) (targets in [0, 1]).
    """
    if logits.shape != targets.shape:
        raise ValueError(f"voxel_bce: logits {logits.shape} != targets {targets.shape}")
    x = logits.astype(jnp.float32)
    y = targets.astype(jnp.float32)
    loss = (1.0 - y) * x + (1.0 + (pos_weight - 1.0) * y) * jax.nn.softplus(-x)
    return _batch_mean(loss.reshape(loss.shape[0], -1).mean(-1), mask)


def vertex_mse(pred, target, mask=None):
    """Paper's L_shape term for one part: sum_i |v_i - v^_i|^2 / |v|, mean over the batch.

    pred, target: (B, V, 3)."""
    if pred.shape != target.shape:
        raise ValueError(f"vertex_mse: pred {pred.shape} != target {target.shape}")
    d2 = jnp.sum(jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32)), -1)  # (B, V)
    return _batch_mean(d2.mean(-1), mask)


def nearest_indices(a, b):
    """(B, N, C), (B, M, C) -> (B, N) int32: the index in b of each point of a's nearest (first
    of ties), without a (B, N, M) array in memory: the squared distances are written per
    coordinate, elementwise, so XLA fuses them into the argmin's reduction. Written as
    |a|^2 - 2 a.b + |b|^2 they would be a matrix product's output, kept whole (850 MB at B 32 and
    two level-4 icospheres; benchmarks/chamfer.py); and a plain min over them would be split by
    XLA:CPU's tree-reduction rewrite, which materialises its input too. A nearest distance is
    then |a - b[index]|, recomputed from the points."""
    d2 = sum(jnp.square(a[:, :, None, c] - b[:, None, :, c]) for c in range(a.shape[-1]))
    return jnp.argmin(d2, axis=-1).astype(jnp.int32)


def nearest_points(a, b):
    """(B, N, C), (B, M, C) -> (B, N, C): each point of a's nearest point of b (nearest_indices)."""
    return jnp.take_along_axis(b, nearest_indices(a, b)[..., None], axis=1)


def vertex_chamfer(pred, target, mask=None):
    """Symmetric Chamfer distance between two vertex sets, blind to which vertex is which:
    mean_i min_j |p_i - t_j|^2 + mean_j min_i |p_i - t_j|^2 per sample, mean over the batch
    (PyTorch3D's chamfer_distance on the vertices). pred (B, N, 3), target (B, M, 3).

    Not the paper's L_shape (per-vertex, vertex_mse): an optional extra term (loss.obj_chamfer)
    that a turned or symmetric object's shape can satisfy before its orientation is learnt. The
    nearest neighbours come from nearest_indices under stop_gradient (no (B, N, M) array is
    kept); the gradient is that of the squared distances to them, as PyTorch3D's.
    """
    if pred.shape[0] != target.shape[0] or pred.shape[-1] != 3 or target.shape[-1] != 3:
        raise ValueError(f"vertex_chamfer: pred {pred.shape} and target {target.shape} must be "
                         f"(B, N, 3) and (B, M, 3)")
    p, t = pred.astype(jnp.float32), target.astype(jnp.float32)
    ps, ts = jax.lax.stop_gradient(p), jax.lax.stop_gradient(t)
    to_t = jnp.take_along_axis(t, nearest_indices(ps, ts)[..., None], 1)  # (B, N, 3): nearest of t
    to_p = jnp.take_along_axis(p, nearest_indices(ts, ps)[..., None], 1)  # (B, M, 3): nearest of p
    per = (jnp.sum(jnp.square(p - to_t), -1).mean(-1) + jnp.sum(jnp.square(t - to_p), -1).mean(-1))
    return _batch_mean(per, mask)


def shape_loss(outputs: dict, hand_verts, obj_verts=None, hand_mask=None):
    """L_shape over both stages: vertex_mse of hand (masked by hand_mask) and object for the
    first-stage keys and, when present, the '_refined' keys. Returns (total, parts dict)."""
    parts = {}
    for suffix in ("", "_refined"):
        if "hand_verts" + suffix in outputs:
            parts["hand" + suffix] = vertex_mse(outputs["hand_verts" + suffix], hand_verts, hand_mask)
        if obj_verts is not None and "obj_verts" + suffix in outputs:
            parts["obj" + suffix] = vertex_mse(outputs["obj_verts" + suffix], obj_verts)
    return sum(parts.values()), parts


def vertex_normals(verts, faces):
    """Area-weighted unit vertex normals from the faces' normals: verts (B, V, 3), faces (F, 3)."""
    v0, v1, v2 = (verts[:, faces[:, i]] for i in range(3))  # (B, F, 3)
    fn = jnp.cross(v1 - v0, v2 - v0)  # (B, F, 3), |fn| = 2 area, outward for outward winding
    vn = jnp.zeros_like(verts)
    for i in range(3):
        vn = vn.at[:, faces[:, i]].add(fn)
    return vn / jnp.maximum(jnp.linalg.norm(vn, axis=-1, keepdims=True), 1e-12)


def contact_loss(hand_verts, obj_verts, obj_faces, tip_ids, contact_thresh: float = 0.1,
                 mask=None):
    """Hasson et al. 2019-style contact loss -> (attraction, repulsion), scalars.

    The distance of a hand vertex to the object surface is taken to its nearest object vertex
    (the object is a dense icosphere mesh). A hand vertex is inside the object when its offset
    from that vertex points against the vertex's outward normal (from the object's face normals).
      attraction: fingertip vertices (tip_ids) closer than contact_thresh are pulled onto the
        surface: sum of their squared distances / number of tips.
      repulsion: hand vertices inside the object are pushed out: sum of their squared distances
        / number of hand vertices.
    hand_verts (B, Vh, 3), obj_verts (B, Vo, 3), obj_faces (Fo, 3) outward winding, cube frame
    (contact_thresh 0.1 = 10 mm at a 200 mm cube).
    """
    hand = hand_verts.astype(jnp.float32)
    obj = obj_verts.astype(jnp.float32)
    nearest = nearest_indices(hand, obj)  # (B, Vh)
    near = jnp.take_along_axis(obj, nearest[..., None], axis=1)  # (B, Vh, 3)
    normals = jnp.take_along_axis(vertex_normals(obj, obj_faces), nearest[..., None], axis=1)
    offset = hand - near
    dist2 = jnp.sum(jnp.square(offset), -1)  # (B, Vh), gradient flows to both meshes
    inside = jnp.sum(offset * jax.lax.stop_gradient(normals), -1) < 0
    tips = dist2[:, jnp.asarray(tip_ids)]  # (B, T)
    close = tips < contact_thresh ** 2
    attraction = jnp.sum(jnp.where(close, tips, 0.0), -1) / tips.shape[1]
    repulsion = jnp.sum(jnp.where(inside, dist2, 0.0), -1) / dist2.shape[1]
    return _batch_mean(attraction, mask), _batch_mean(repulsion, mask)
