"""Pick numpy or jax.numpy to match the input arrays (so one function serves both)."""
import jax
import jax.numpy as jnp
import numpy as np


def array_namespace(*arrays):
    """`jnp` if any argument is a jax array (tracers included), else `np`."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np
