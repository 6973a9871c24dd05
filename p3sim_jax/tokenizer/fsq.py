"""Finite Scalar Quantization (Mentzer et al., 2023, "FSQ: VQ-VAE made simple").

Each of the d dimensions of a code vector is bounded to a fixed number of levels
L_i and rounded; the code book is the implicit grid of prod(L_i) points. The math
follows the published reference exactly:

  bound(z)  = tanh(z + shift) * half_l - offset,   half_l = (L - 1) * (1 - eps) / 2,
              offset = 0.5 for even L else 0, shift = tan(offset / half_l)
  quantize  = round_ste(bound(z)) / (L // 2)       (values in [-1, 1])
  index     = sum_i (code_i * (L_i // 2) + L_i // 2) * basis_i,  basis = cumprod([1] + L[:-1])

(`tan` is what the reference uses; the exact inverse would be `arctanh`. The two agree
to O(x^5) and give identical integer grids.) The even-level half-step shift makes the
rounded grid {-L/2, ..., L/2 - 1}: exactly L values.

Multi-codebook use: the quantizer acts on the last axis, so `z` of shape
(..., n_codes, d) quantizes every code position independently (one FSQ per position,
with shared levels); `codes_to_indexes` gives (..., n_codes) int32.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def round_ste(z: jax.Array) -> jax.Array:
  """Round with a straight-through (identity) gradient."""
  return z + jax.lax.stop_gradient(jnp.round(z) - z)


class FSQ:
  """A finite scalar quantizer over the last axis; stateless (no parameters)."""

  def __init__(self, levels: Sequence[int], eps: float = 1e-3):
    levels = [int(l) for l in levels]
    if not levels or any(l < 2 for l in levels):
      raise ValueError(f"FSQ levels must be a non-empty list of ints >= 2, got {levels}")
    if int(np.prod(levels, dtype=np.int64)) >= 2**31:
      raise ValueError(f"FSQ code book {np.prod(levels)} does not fit int32 indexes")
    self.levels = tuple(levels)
    self.eps = float(eps)
    self._levels = np.asarray(levels, np.float32)
    self._basis = np.concatenate([[1], np.cumprod(levels[:-1])]).astype(np.int64)
    self._half_width = (np.asarray(levels) // 2).astype(np.float32)

  @property
  def dim(self) -> int:
    """Number of scalar dimensions of one code vector."""
    return len(self.levels)

  @property
  def codebook_size(self) -> int:
    return int(np.prod(self.levels, dtype=np.int64))

  def bound(self, z: jax.Array) -> jax.Array:
    """Squash z (..., d) into (-L/2, L/2) per dimension (half-step shifted for even L)."""
    self._check_last_axis(z)
    half_l = (self._levels - 1) * (1 - self.eps) / 2
    offset = np.where(self._levels % 2 == 1, 0.0, 0.5).astype(np.float32)
    shift = np.tan(offset / half_l).astype(np.float32)
    return jnp.tanh(z + shift) * half_l - offset

  def quantize(self, z: jax.Array) -> jax.Array:
    """Quantized codes in [-1, 1], same shape as z; straight-through gradient."""
    return round_ste(self.bound(z)) / self._half_width

  def codes_to_indexes(self, codes: jax.Array) -> jax.Array:
    """Codes (..., d) on the grid -> int32 indexes (...) by mixed radix."""
    self._check_last_axis(codes)
    digits = jnp.round(codes * self._half_width + self._half_width).astype(jnp.int32)
    return jnp.sum(digits * self._basis.astype(np.int32), axis=-1).astype(jnp.int32)

  def indexes_to_codes(self, indexes: jax.Array) -> jax.Array:
    """int indexes (...) -> codes (..., d) in [-1, 1]."""
    indexes = jnp.asarray(indexes)
    if not jnp.issubdtype(indexes.dtype, jnp.integer):
      raise TypeError(f"FSQ indexes must be integers, got {indexes.dtype}")
    digits = (indexes[..., None] // self._basis.astype(np.int32)) % self._levels.astype(np.int32)
    return (digits.astype(jnp.float32) - self._half_width) / self._half_width

  def all_codes(self) -> jax.Array:
    """The whole code book, (codebook_size, d), in index order."""
    return self.indexes_to_codes(jnp.arange(self.codebook_size, dtype=jnp.int32))

  def _check_last_axis(self, z) -> None:
    if z.shape[-1] != self.dim:
      raise ValueError(
        f"FSQ with levels {list(self.levels)} expects a last axis of {self.dim}, got shape {tuple(z.shape)}"
      )

  def __repr__(self) -> str:
    return f"FSQ(levels={list(self.levels)})"
