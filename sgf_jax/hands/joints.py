"""Hand joint orders (SPEC 7, 9) and the permutations between them.

Canonical order inside sgf_jax (= DexYCB = manopth output): 0 wrist, then thumb, index, middle,
ring, little, each MCP -> PIP -> DIP -> tip (thumb: CMC -> MCP -> IP -> tip).

HO-3D native order: 0 wrist, 1-3 index, 4-6 middle, 7-9 little, 10-12 ring, 13-15 thumb, 16-20
tips (thumb, index, middle, ring, little) - i.e. MANO's 16 joints followed by the 5 tips.

Every permutation P here is applied as `x[..., P, :]` and works on numpy and jnp arrays.
"""
import numpy as np

from sgf_jax.geometry._xp import array_namespace

NUM_JOINTS = 21

CANONICAL_NAMES = (
    "wrist",
    "thumb_mcp", "thumb_pip", "thumb_dip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)

# MANO's 16 kinematic joints: 0 wrist, 1-3 index, 4-6 middle, 7-9 little, 10-12 ring, 13-15 thumb.
MANO_PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], np.int32)

# canonical[i] = ho3d_native[HO3D_TO_CANONICAL[i]]  (SPEC 7)
HO3D_TO_CANONICAL = np.array(
    [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20], np.int32)
# ho3d_native[i] = canonical[CANONICAL_TO_HO3D[i]]
CANONICAL_TO_HO3D = np.argsort(HO3D_TO_CANONICAL).astype(np.int32)

# DexYCB's joint_3d is already in the canonical order.
DEXYCB_TO_CANONICAL = np.arange(NUM_JOINTS, dtype=np.int32)
CANONICAL_TO_DEXYCB = DEXYCB_TO_CANONICAL

# The 16 MANO joints + 5 tips (thumb, index, middle, ring, little) stacked as (21, 3) are in the
# HO-3D native order, so the same permutation takes them to canonical.
MANO21_TO_CANONICAL = HO3D_TO_CANONICAL
# Canonical slot of each MANO joint 0..15 (the non-tip joints).
MANO16_CANONICAL_SLOT = CANONICAL_TO_HO3D[:16].copy()
# Canonical slots of the tips, thumb..little.
CANONICAL_TIP_SLOTS = np.array([4, 8, 12, 16, 20], np.int32)


def _check(joints):
    if joints.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints: expected (..., 21, 3), got shape {joints.shape}")


def ho3d_to_canonical(joints):
    """(..., 21, 3) HO-3D native order -> canonical order."""
    _check(joints)
    return joints[..., HO3D_TO_CANONICAL, :]


def canonical_to_ho3d(joints):
    """(..., 21, 3) canonical order -> HO-3D native order (for HO-3D submissions)."""
    _check(joints)
    return joints[..., CANONICAL_TO_HO3D, :]


def dexycb_to_canonical(joints):
    """(..., 21, 3) DexYCB order -> canonical (the identity; kept so the boundary is explicit)."""
    _check(joints)
    return joints[..., DEXYCB_TO_CANONICAL, :]


def canonical_to_dexycb(joints):
    """(..., 21, 3) canonical -> DexYCB order (the identity)."""
    _check(joints)
    return joints[..., CANONICAL_TO_DEXYCB, :]


def mano16_to_canonical(joints16, tips):
    """MANO's 16 joints (..., 16, 3) + tips (..., 5, 3) thumb..little -> (..., 21, 3) canonical."""
    if joints16.shape[-2:] != (16, 3) or tips.shape[-2:] != (5, 3):
        raise ValueError(f"expected (..., 16, 3) and (..., 5, 3), got {joints16.shape}, {tips.shape}")
    xp = array_namespace(joints16, tips)
    return xp.concatenate([joints16, tips], axis=-2)[..., MANO21_TO_CANONICAL, :]
