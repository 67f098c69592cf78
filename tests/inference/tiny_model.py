"""A tiny stand-in network with the HandObjectNet inference signature, for artifact tests."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class TinyNet(nn.Module):
    """(vd_pose (B,G,G,G,1), vd_shape (B,g,g,g,1)) -> cube-frame hand/object verts and keypoints."""

    num_hand: int = 6
    num_obj: int = 4
    sgf_conv: bool = False  # sgf_jax's Conv3D (on CPU: its C++ kernels) instead of flax's

    @nn.compact
    def __call__(self, vd_pose, vd_shape):
        if self.sgf_conv:
            from sgf_jax.models.conv3d import Conv3D
            x = Conv3D(4, 3)(vd_pose)
        else:
            x = nn.Conv(4, (3, 3, 3))(vd_pose)
        x = nn.BatchNorm(use_running_average=True)(x)
        x = jnp.mean(nn.relu(x), axis=(1, 2, 3))  # (B, 4)
        y = jnp.mean(vd_shape, axis=(1, 2, 3))     # (B, 1)
        h = jnp.concatenate([x, y], axis=-1)
        hand = nn.tanh(nn.Dense(self.num_hand * 3)(h)).reshape(-1, self.num_hand, 3)
        obj = nn.tanh(nn.Dense(self.num_obj * 3)(h)).reshape(-1, self.num_obj, 3)
        joints = nn.tanh(nn.Dense(21 * 3)(h)).reshape(-1, 21, 3)
        return {"hand_verts": hand, "obj_verts": obj, "hand_joints": joints, "occupancy": jax.nn.sigmoid(h)}


def make(grid=8, seed=0, sgf_conv=False):
    """-> (infer_fn(variables, vd_pose, vd_shape), variables, hand_faces, obj_faces)."""
    net = TinyNet(sgf_conv=sgf_conv)
    g = grid // 2
    variables = net.init(jax.random.key(seed), jnp.zeros((1, grid, grid, grid, 1)), jnp.zeros((1, g, g, g, 1)))
    variables = jax.tree.map(np.asarray, variables)
    infer = lambda v, a, b: net.apply(v, a, b)
    return infer, variables, np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]]), np.array([[0, 1, 2], [1, 2, 3]])
