"""Device-side expansion of a host batch (pure jnp, called inside the jitted train step).

Host batches travel compact: V_D and the shape targets bit-packed along z, heatmaps as separable
per-axis factors (docs/interfaces.md "examples"). `expand_batch` turns them into the float32 dense
tensors the networks and losses use; everything else passes through unchanged.
"""
import jax.numpy as jnp

from sgf_jax.geometry import heatmaps, voxels


def expand_batch(batch: dict, pose_grid: int, shape_grid: int) -> dict:
    """Batch dict -> the same dict plus dense fields (all float32, channel-last):

    vd_pose (B, G, G, G, 1), vd_shape (B, g, g, g, 1), hm_hand (B, g, g, g, 21),
    hm_obj (B, g, g, g, 8), vox (B, g, g, g, 2) = (hand, object) surface-voxel targets.
    The packed inputs vd_pose / vd_shape are replaced; the factors and packed vox_* are kept.
    """
    G, g = pose_grid, shape_grid
    for key, grid in (("vd_pose", G), ("vd_shape", g), ("vox_hand", g), ("vox_obj", g)):
        shape = batch[key].shape
        if shape[-3:] != (grid, grid, voxels.packed_size(grid)):
            raise ValueError(f"expand_batch: {key} has shape {shape}, expected "
                             f"(B, {grid}, {grid}, {voxels.packed_size(grid)}) for grid {grid}")
    unpack = lambda key, grid: voxels.unpack_bits(jnp.asarray(batch[key]), grid).astype(jnp.float32)
    out = dict(batch)
    out["vd_pose"] = unpack("vd_pose", G)[..., None]
    out["vd_shape"] = unpack("vd_shape", g)[..., None]
    out["hm_hand"] = heatmaps.expand_factors(jnp.asarray(batch["hm_hand_factors"], jnp.float32))
    out["hm_obj"] = heatmaps.expand_factors(jnp.asarray(batch["hm_obj_factors"], jnp.float32))
    out["vox"] = jnp.stack([unpack("vox_hand", g), unpack("vox_obj", g)], axis=-1)
    return out
