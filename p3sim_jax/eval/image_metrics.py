"""PSNR and SSIM in JAX (jit-able, batched over leading axes, optionally masked).

Images are float in [0, 1] with channels last. Definitions follow what the public benchmarks
compute with scikit-image (`structural_similarity(..., channel_axis=-1, data_range=1)`):
a 7x7 uniform window, sample covariances (N / (N - 1)), K1 = 0.01, K2 = 0.03, and the mean of
the SSIM map over the pixels whose window lies fully inside the image, averaged over channels.

Masked variants average the per-pixel error (PSNR) or the SSIM map (SSIM, at window centres)
over the pixels where `mask` is True; an empty mask gives NaN, which aggregation skips.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SSIM_WINDOW = 7
SSIM_K1 = 0.01
SSIM_K2 = 0.03


def _masked_mean(x: jax.Array, mask: jax.Array | None, axes: tuple[int, ...]) -> jax.Array:
  if mask is None:
    return jnp.mean(x, axis=axes)
  m = jnp.broadcast_to(mask.astype(x.dtype), x.shape)
  count = jnp.sum(m, axis=axes)
  return jnp.where(count > 0, jnp.sum(x * m, axis=axes) / jnp.maximum(count, 1), jnp.nan)


def mse(pred: jax.Array, target: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """Mean squared error over (H, W, C); `mask` is (..., H, W) bool."""
  err = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32))
  return _masked_mean(err, None if mask is None else mask[..., None], (-3, -2, -1))


def psnr(pred: jax.Array, target: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """10 log10(1 / MSE) for images in [0, 1]; +inf for identical images."""
  return 10.0 * jnp.log10(1.0 / mse(pred, target, mask))


def _box_valid(x: jax.Array, size: int) -> jax.Array:
  """Mean over each size x size window that fits inside the image: (..., H, W) -> (..., H-s+1, W-s+1).

  Separable sums of shifted slices: `size` adds per axis, so float32 rounding stays at a
  few ulps (running cumulative sums lose ~1e-4 of SSIM to cancellation).
  """
  h, w = x.shape[-2] - size + 1, x.shape[-1] - size + 1
  rows = sum(x[..., :, k : k + w] for k in range(size))
  return sum(rows[..., k : k + h, :] for k in range(size)) / (size * size)


def ssim_map(pred: jax.Array, target: jax.Array, data_range: float = 1.0, win_size: int = SSIM_WINDOW) -> jax.Array:
  """SSIM at every window centre: (..., H, W, C) -> (..., H-w+1, W-w+1, C)."""
  # Windows are summed in float32 after centring on 0.5: the variances are differences
  # of near-equal terms, and centring keeps their cancellation error ~1e-7.
  x = jnp.moveaxis(pred.astype(jnp.float32) - 0.5 * data_range, -1, -3)
  y = jnp.moveaxis(target.astype(jnp.float32) - 0.5 * data_range, -1, -3)
  n = win_size * win_size
  cov_norm = n / (n - 1.0)
  ux, uy = _box_valid(x, win_size), _box_valid(y, win_size)
  vx = cov_norm * (_box_valid(x * x, win_size) - ux * ux)
  vy = cov_norm * (_box_valid(y * y, win_size) - uy * uy)
  vxy = cov_norm * (_box_valid(x * y, win_size) - ux * uy)
  # SSIM is invariant to the common shift only through the covariance terms; the mean terms
  # must use the uncentred means.
  ux, uy = ux + 0.5 * data_range, uy + 0.5 * data_range
  c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
  s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
  return jnp.moveaxis(s, -3, -1)


def ssim(pred: jax.Array, target: jax.Array, mask: jax.Array | None = None, data_range: float = 1.0) -> jax.Array:
  """Mean SSIM as scikit-image computes it (channel axis last). `mask`: (..., H, W) bool."""
  if pred.shape[-3] < SSIM_WINDOW or pred.shape[-2] < SSIM_WINDOW:
    raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW}, got {pred.shape}")
  s = ssim_map(pred, target, data_range)
  if mask is not None:
    pad = (SSIM_WINDOW - 1) // 2
    mask = mask[..., pad : mask.shape[-2] - pad, pad : mask.shape[-1] - pad, None]
  return _masked_mean(s, mask, (-3, -2, -1))


def check_image_pair(pred, target, what: str = "images") -> None:
  """Shape / range validation for the public (non-jitted) entry points."""
  import numpy as np  # local: only used for host-side checks

  pred, target = np.asarray(pred), np.asarray(target)
  if pred.shape != target.shape or pred.ndim < 3 or pred.shape[-1] != 3:
    raise ValueError(f"{what}: expected matching (..., H, W, 3), got {pred.shape} and {target.shape}")
  for name, x in (("prediction", pred), ("target", target)):
    if not np.all(np.isfinite(x)) or x.min() < 0 or x.max() > 1:
      raise ValueError(f"{what}: {name} must be finite and in [0, 1]")
