"""sgf_jax: ShapeGraFormer (hand-object meshes from one depth map) in JAX/Flax."""

__version__ = "0.1.0"
