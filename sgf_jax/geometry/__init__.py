"""Geometry (pure numpy + jnp, no flax): camera, voxels, heatmaps, icosphere, mesh graphs, rotations."""
from sgf_jax.geometry.camera import OPENGL_TO_OPENCV, depth_to_points, gl_to_cv, project
from sgf_jax.geometry.graph import MeshGraph, dense_laplacian, mesh_graph, union, unique_edges
from sgf_jax.geometry.heatmaps import decode, dense_heatmaps, expand_factors, gaussian_factors
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle, rot_z
from sgf_jax.geometry.voxels import (crop, denormalize, from_grid, normalize, pack_bits, to_grid,
                                     unpack_bits, voxelize, voxelize_jnp)
