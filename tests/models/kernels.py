"""The skip the model tests share where they need the C++ CPU kernels in use."""
import jax.numpy as jnp
import pytest

from sgf_jax.models import cpu_kernels


def kernels_or_skip():
    """Skips the calling test unless the C++ kernels run here (float32 on one CPU device, built);
    returns the cpu_kernels module."""
    if not cpu_kernels.usable(jnp.float32):
        pytest.skip("the C++ CPU kernels are not in use here (no compiler, GPU, or several devices)")
    return cpu_kernels
