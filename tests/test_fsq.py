"""FSQ: the published bound/rounding math, the mixed-radix index map, the gradient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3sim_jax.tokenizer import FSQ


def reference_bound(z, levels, eps=1e-3):
  """The published formula, written independently in NumPy (float64)."""
  levels = np.asarray(levels, np.float64)
  half_l = (levels - 1) * (1 - eps) / 2
  offset = np.where(levels % 2 == 1, 0.0, 0.5)
  shift = np.tan(offset / half_l)
  return np.tanh(z + shift) * half_l - offset


@pytest.mark.parametrize("levels", [[8, 5, 4, 3], [2, 7], [8, 8, 8, 5, 5, 5]])
def test_bound_matches_published_formula(levels):
  z = np.random.default_rng(0).normal(0, 3, (256, len(levels))).astype(np.float32)
  got = np.asarray(FSQ(levels).bound(jnp.asarray(z)))
  np.testing.assert_allclose(got, reference_bound(z, levels), atol=2e-6)


@pytest.mark.parametrize("L", [2, 3, 4, 5, 7, 8, 16])
def test_rounded_bound_takes_exactly_L_values(L):
  fsq = FSQ([L])
  z = jnp.linspace(-20, 20, 20001)[:, None]
  values = np.unique(np.round(np.asarray(fsq.bound(z))))
  want = np.arange(-(L // 2), L - L // 2)  # even: -L/2..L/2-1 (half-step shift); odd: symmetric
  np.testing.assert_array_equal(values, want)
  q = np.unique(np.asarray(fsq.quantize(z)))
  np.testing.assert_allclose(q, want / (L // 2), atol=1e-7)
  assert q.min() >= -1 and q.max() <= 1


def test_index_bijection_over_whole_codebook():
  fsq = FSQ([3, 4, 5, 2])
  idx = jnp.arange(fsq.codebook_size, dtype=jnp.int32)
  codes = fsq.indexes_to_codes(idx)
  assert codes.shape == (120, 4)
  np.testing.assert_array_equal(np.asarray(fsq.codes_to_indexes(codes)), np.arange(120))
  assert len({tuple(c) for c in np.asarray(codes).tolist()}) == 120  # all distinct


def test_mixed_radix_is_first_dimension_fastest():
  fsq = FSQ([8, 8, 8, 5, 5, 5])
  assert fsq.codebook_size == 64000
  # digits (d0..d5) -> d0 + 8 d1 + 64 d2 + 512 d3 + 2560 d4 + 12800 d5
  digits = np.array([3, 0, 7, 1, 4, 2])
  half = np.array([4, 4, 4, 2, 2, 2])
  codes = (digits - half) / half
  assert int(fsq.codes_to_indexes(jnp.asarray(codes, jnp.float32))) == 3 + 7 * 64 + 512 + 4 * 2560 + 2 * 12800
  idx = np.random.default_rng(1).integers(0, 64000, (50,))
  np.testing.assert_array_equal(np.asarray(fsq.codes_to_indexes(fsq.indexes_to_codes(idx))), idx)
  assert np.asarray(fsq.codes_to_indexes(fsq.indexes_to_codes(idx))).dtype == np.int32


def test_quantize_is_on_grid_and_multi_codebook_shapes():
  fsq = FSQ([8, 5, 5])
  z = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 4, 3)) * 2  # (..., n_codes=4, d=3)
  q = fsq.quantize(z)
  idx = fsq.codes_to_indexes(q)
  assert idx.shape == (2, 3, 4) and idx.dtype == jnp.int32
  np.testing.assert_allclose(np.asarray(fsq.indexes_to_codes(idx)), np.asarray(q), atol=1e-7)
  assert int(idx.min()) >= 0 and int(idx.max()) < fsq.codebook_size


def test_straight_through_gradient_is_the_bound_gradient():
  fsq = FSQ([8, 5])
  z = jnp.array([[0.3, -1.2], [2.0, 0.01]])
  g_q = jax.grad(lambda z: jnp.sum(fsq.quantize(z) * jnp.array([1.0, 2.0])))(z)
  g_b = jax.grad(lambda z: jnp.sum(fsq.bound(z) / jnp.array([4.0, 2.0]) * jnp.array([1.0, 2.0])))(z)
  np.testing.assert_allclose(np.asarray(g_q), np.asarray(g_b), rtol=1e-6)
  assert float(jnp.abs(g_q).min()) > 0  # rounding does not kill the gradient


def test_bad_inputs():
  with pytest.raises(ValueError, match="levels"):
    FSQ([1, 4])
  with pytest.raises(ValueError, match="last axis of 2"):
    FSQ([4, 4]).quantize(jnp.zeros((3, 5)))
  with pytest.raises(TypeError, match="integers"):
    FSQ([4, 4]).indexes_to_codes(jnp.zeros((3,)))
