"""Networks (Flax Linen, channel-last voxels): PoseNet, VoxelNet, GraFormer / ShapeGraFormer,
the HandObjectNet pipeline and the losses. Import the submodules directly, e.g.
`from sgf_jax.models.pipeline import HandObjectNet, HandObjectNetConfig`."""
