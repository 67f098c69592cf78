"""Test-wide settings: CPU only, deterministic, quiet."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# Same PRNG as the training configs (configs/common.py: prng_impl): parameter initialisers
# compile 3-4x faster under jit on XLA:CPU than with threefry (benchmarks/init_compile.py).
# Inherited by test subprocesses.
os.environ.setdefault("JAX_DEFAULT_PRNG_IMPL", "rbg")
