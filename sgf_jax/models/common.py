"""Small helpers shared by the model modules: compute dtypes and initialisers."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def compute_dtype(name: str):
    """'float32' | 'bfloat16' -> jnp dtype (parameters always stay float32)."""
    if name not in DTYPES:
        raise ValueError(f"compute dtype must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def v2v_normal(key, shape, dtype=jnp.float32):
    """N(0, 0.001) as V2V-PoseNet initialises its convolutions (std 0.001)."""
    return 0.001 * jax.random.normal(key, shape, dtype)


def torch_cheb_xavier_normal(key, shape, dtype=jnp.float32):
    """Xavier-normal of the official GraFormer ChebConv weight (K+1, 1, Cin, Cout), stored (K+1, Cin, Cout).

    torch computes fan_in = Cin * Cout and fan_out = (K+1) * Cin * Cout for that 4-D tensor, so
    std = sqrt(2 / ((K + 2) * Cin * Cout)); we keep the reference's (small) scale.
    """
    k1, cin, cout = shape
    std = np.sqrt(2.0 / ((k1 + 1) * cin * cout))
    return std * jax.random.normal(key, shape, dtype)
