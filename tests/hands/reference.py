"""Plain numpy references for the hand tests (no sgf_jax code): textbook 4x4 skinning."""
import numpy as np


def chain_skinning(v_posed, joints_rest, rotations, weights, parents):
    """Linear blend skinning with 4x4 matrices, one joint at a time, float64, one example:
    world_k = world_parent @ [R_k | j_k - j_parent]; a vertex moves by
    sum_k w_k world_k @ [I | -j_k]. Returns (verts (V, 3), posed joints (J, 3))."""
    J = len(parents)
    world = np.zeros((J, 4, 4))
    for k in range(J):
        local = np.eye(4)
        local[:3, :3] = rotations[k]
        local[:3, 3] = joints_rest[k] - (joints_rest[parents[k]] if parents[k] >= 0 else 0.0)
        world[k] = local if parents[k] < 0 else world[parents[k]] @ local
    joints = world[:, :3, 3].copy()
    for k in range(J):
        world[k, :3, 3] -= world[k, :3, :3] @ joints_rest[k]
    T = np.tensordot(weights, world, axes=(1, 0))  # (V, 4, 4)
    verts = np.einsum("vab,vb->va", T, np.c_[v_posed, np.ones(len(v_posed))])[:, :3]
    return verts, joints
