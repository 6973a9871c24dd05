"""One-level 2D Haar wavelet transform (the HLQ input transform) and its inverse.

Haar's 2x2 support tiles the 16x16 patch grid exactly, so the transform itself moves no
information across patch boundaries (a longer filter such as CDF 5/3 would need
per-patch boundary extension to stay local). The orthonormal form (factors of 1/2)
keeps the energy of every band comparable; the inverse is exact up to float rounding.

Layout: (B, H, W, C) -> (B, H/2, W/2, 4C) with channel blocks [LL, LH, HL, HH], each C
wide (LL = low-pass both axes; LH = vertical detail; HL = horizontal detail).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def haar_dwt(x: jax.Array) -> jax.Array:
  """Forward one-level 2D Haar DWT of (B, H, W, C) with even H and W."""
  if x.ndim != 4:
    raise ValueError(f"haar_dwt expects (B, H, W, C), got shape {x.shape}")
  b, h, w, c = x.shape
  if h % 2 or w % 2:
    raise ValueError(f"haar_dwt needs even H and W, got {h}x{w}")
  x = x.reshape(b, h // 2, 2, w // 2, 2, c)
  x00, x01 = x[:, :, 0, :, 0], x[:, :, 0, :, 1]
  x10, x11 = x[:, :, 1, :, 0], x[:, :, 1, :, 1]
  ll = (x00 + x01 + x10 + x11) * 0.5
  lh = (x00 + x01 - x10 - x11) * 0.5
  hl = (x00 - x01 + x10 - x11) * 0.5
  hh = (x00 - x01 - x10 + x11) * 0.5
  return jnp.concatenate([ll, lh, hl, hh], axis=-1)


def haar_idwt(y: jax.Array) -> jax.Array:
  """Inverse of `haar_dwt`: (B, h, w, 4C) -> (B, 2h, 2w, C)."""
  if y.ndim != 4 or y.shape[-1] % 4:
    raise ValueError(f"haar_idwt expects (B, h, w, 4C), got shape {y.shape}")
  b, h, w, c4 = y.shape
  ll, lh, hl, hh = jnp.split(y, 4, axis=-1)
  x00 = (ll + lh + hl + hh) * 0.5
  x01 = (ll + lh - hl - hh) * 0.5
  x10 = (ll - lh + hl - hh) * 0.5
  x11 = (ll - lh - hl + hh) * 0.5
  top = jnp.stack([x00, x01], axis=3)  # (B, h, w, 2, C)
  bottom = jnp.stack([x10, x11], axis=3)
  x = jnp.stack([top, bottom], axis=2)  # (B, h, 2, w, 2, C)
  return x.reshape(b, 2 * h, 2 * w, c4 // 4)
