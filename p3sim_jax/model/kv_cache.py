"""Psi's KV cache: the keys and values of every layer, (k, v), each
(num_layers, batch, kv_heads, max_len, head_dim).

Psi.hidden reads a layer's slice (batch, kv_heads, max_len, head_dim) inside the layer loop
without writing it, and writes the new tokens' keys/values of all layers once, after the
loop (`write`). That layout and that order make a decode step two batched matmuls per
layer over the cache with no copy of it (kernels/cached_attention.py); the dtype is
kernels.cached_attention.cache_dtype's.
"""

from __future__ import annotations

import jax.numpy as jnp

from p3sim_jax.kernels.cached_attention import cache_dtype
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.logical import constrain

AXES = ("layers", "batch", "act_kv_heads", "length", None)


def init(cfg: PsiConfig, batch: int, max_len: int, dtype=None):
  """An empty cache (k, v) for `batch` rows of up to `max_len` tokens."""
  shape = (cfg.num_layers, batch, cfg.kv_heads, max_len, cfg.head_dim)
  dt = dtype or cache_dtype(cfg.dtype)
  return constrain_axes((jnp.zeros(shape, dt), jnp.zeros(shape, dt)))


def constrain_axes(cache):
  """The cache sharded by the active logical-axis rules (a no-op without them)."""
  return tuple(constrain(c, AXES) for c in cache)


def write(cache, k_new, v_new, cache_index):
  """k_new/v_new (L, B, W, KV, hd) into the cache at row b's indices cache_index[b] + [0, W)
  (indices past the cache's end are dropped)."""
  _, b, w, _, _ = k_new.shape
  rows = jnp.arange(b)[:, None]
  idx = cache_index[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :]  # (B, W)
  ck, cv = cache
  # advanced indices (rows, idx) around a slice: the update is laid out (B, W, L, KV, hd)
  ck = ck.at[:, rows, :, idx].set(k_new.transpose(1, 2, 0, 3, 4).astype(ck.dtype), mode="drop")
  cv = cv.at[:, rows, :, idx].set(v_new.transpose(1, 2, 0, 3, 4).astype(cv.dtype), mode="drop")
  return constrain_axes((ck, cv))
