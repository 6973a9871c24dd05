"""sampling.keys.as_key: the one key contract of the sampler and the simulator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3sim_jax.sampling.keys import as_key


def _data(key):
  return np.asarray(jax.random.key_data(key))


def test_seeds_typed_keys_and_raw_key_data_give_the_same_key():
  want = _data(jax.random.key(7))
  for key in (7, np.int64(7), jax.random.key(7), jax.random.PRNGKey(7), np.asarray(jax.random.PRNGKey(7))):
    out = as_key(key)
    assert jnp.issubdtype(out.dtype, jax.dtypes.prng_key) and out.shape == ()
    np.testing.assert_array_equal(_data(out), want)


def test_other_inputs_are_rejected_clearly():
  with pytest.raises(ValueError, match="single PRNG key"):
    as_key(jax.random.split(jax.random.key(0), 2))
  for bad in (1.5, "7", True, None, jnp.zeros((3,), jnp.uint32), jnp.zeros((2,), jnp.int32)):
    with pytest.raises(TypeError, match="key must be"):
      as_key(bad)
