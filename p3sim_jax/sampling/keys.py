"""PRNG keys from what callers pass as a key."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def as_key(key) -> jax.Array:
  """One typed PRNG key from `key`: an int seed (jax.random.key(seed)), a scalar typed key
  (returned as is), or legacy raw key data, uint32 (2,) (wrapped, as jax.random.PRNGKey
  makes). Anything else is a TypeError; a batch of keys is a ValueError."""
  if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
    return jax.random.key(int(key))
  if isinstance(key, (jax.Array, np.ndarray)):
    key = jnp.asarray(key)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
      if key.shape != ():
        raise ValueError(f"key must be a single PRNG key, got shape {key.shape}")
      return key
    if key.dtype == jnp.uint32 and key.shape == (2,):
      return jax.random.wrap_key_data(key)
  raise TypeError(f"key must be an int seed, a scalar jax PRNG key or uint32 (2,) key data, got {key!r}")
