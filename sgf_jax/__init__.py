"""sgf_jax: ShapeGraFormer (hand-object meshes from one depth map) in JAX/Flax."""

from sgf_jax import runtime as _runtime

__version__ = "0.1.0"

# XLA:CPU: Eigen instead of YNNPACK for convolutions and dots (1.6x faster voxel CNN steps at the paper grid);
# must happen before JAX starts its backends. SGF_JAX_XLA_CPU_FLAGS=0 turns it off (runtime.py).
_runtime.configure_xla_cpu()
# glibc, opt-in (SGF_JAX_MALLOC=1): keep freed memory for the next step instead of mmap/munmap-ing
# XLA's large temporary buffers each run; slower compiles (runtime.py).
_runtime.configure_malloc()
