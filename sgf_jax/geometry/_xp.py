"""Pick numpy or jax.numpy to match the input arrays (so one function serves both)."""
import jax
import jax.numpy as jnp
import numpy as np


def array_namespace(*arrays):
    """`jnp` if any argument is a jax array (tracers included), else `np`."""
    for a in arrays:  # numpy arrays first: isinstance against jax.Array (an ABC) costs ~10 us
        if type(a) is not np.ndarray and isinstance(a, jax.Array):
            return jnp
    return np
