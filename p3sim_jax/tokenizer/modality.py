"""Per-modality maps between user units and the HLQ model space.

  rgb   : [0, 1] colour            <-> 2x - 1                      (in [-1, 1])
  depth : z-depth (0/inf = none)   <-> 2d - 1, d = clip(disparity_scale / z, 0, 1)
          (normalised disparity: the paper conditions on disparity with a maximum of 0.6;
           no measurement maps to d = 0, i.e. infinitely far, and decodes back to 0)
  flow  : pixels (dx, dy)          <-> flow / (flow_scale * (W, H))

`to_model` also returns the mask of pixels the loss and metrics count: everywhere for rgb
and depth (an invalid depth pixel is a real target: "no measurement"), the caller's
validity mask for flow.
"""

from __future__ import annotations

import jax.numpy as jnp

from p3sim_jax.tokenizer.config import HLQConfig


def to_model(cfg: HLQConfig, x):
  """User-space (B, H, W, C) -> model space (B, H, W, C)."""
  if cfg.modality == "rgb":
    return x * 2.0 - 1.0
  if cfg.modality == "depth":
    return depth_to_disparity(cfg, x) * 2.0 - 1.0
  h, w = x.shape[1:3]
  return x / (cfg.flow_scale * jnp.asarray([w, h], jnp.float32))


def from_model(cfg: HLQConfig, y):
  """Model space (B, H, W, C) -> user space (rgb clipped to [0, 1]; depth z, 0 = none)."""
  if cfg.modality == "rgb":
    return jnp.clip((y + 1.0) * 0.5, 0.0, 1.0)
  if cfg.modality == "depth":
    return disparity_to_depth(cfg, (y + 1.0) * 0.5)
  h, w = y.shape[1:3]
  return y * (cfg.flow_scale * jnp.asarray([w, h], jnp.float32))


def depth_to_disparity(cfg: HLQConfig, z):
  """Normalised disparity in [0, 1]; 0 where z is 0, negative or +inf (no measurement)."""
  valid = jnp.isfinite(z) & (z > 0)
  d = cfg.disparity_scale / jnp.where(valid, z, 1.0)
  return jnp.where(valid, jnp.clip(d, 0.0, 1.0), 0.0)


def disparity_to_depth(cfg: HLQConfig, d):
  d = jnp.clip(d, 0.0, 1.0)
  ok = d > cfg.min_disparity
  return jnp.where(ok, cfg.disparity_scale / jnp.where(ok, d, 1.0), 0.0)
