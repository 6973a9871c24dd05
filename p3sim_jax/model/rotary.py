"""Rotary embeddings over the four coordinate axes (x, y, t, c).

The head dimension is split into four sections, one per axis (PsiConfig.sections); within a
section, pair i rotates by pos_axis * theta^(-2i / section). Pairs are laid out "rotate-half"
style: the first half of the head holds the pairs' first elements. So the dot product of a
rotated query and key depends on the coordinates only through their differences per axis,
which is what lets random-order (LRAS) patches attend by relative location.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def rotary_tables(positions: jax.Array, sections: tuple[int, ...], theta: float):
  """positions int (B, L, 4) -> (cos, sin), each float32 (B, L, 1, head_dim // 2).

  Computed once per forward pass and shared by every layer's queries and keys: the
  optimization barrier keeps them one computed table (left to itself, XLA fuses cos and sin
  into every layer's rotation, recomputing them once per head, forward and backward)."""
  freqs, axis_of_pair = [], []
  for axis, dim in enumerate(sections):
    half = dim // 2
    freqs.append(theta ** (-np.arange(half, dtype=np.float64) * 2.0 / max(dim, 1)))
    axis_of_pair.append(np.full(half, axis))
  freqs = jnp.asarray(np.concatenate(freqs), jnp.float32)
  axis_of_pair = np.concatenate(axis_of_pair)
  angles = positions.astype(jnp.float32)[..., axis_of_pair] * freqs  # (B, L, hd/2)
  return jax.lax.optimization_barrier((jnp.cos(angles)[:, :, None, :], jnp.sin(angles)[:, :, None, :]))


def apply_rotary(x: jax.Array, tables) -> jax.Array:
  """x (B, L, heads, hd); tables from rotary_tables. Rotation in fp32, result in x's dtype."""
  cos, sin = tables
  half = x.shape[-1] // 2
  xf = x.astype(jnp.float32)
  x1, x2 = xf[..., :half], xf[..., half:]
  return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)
