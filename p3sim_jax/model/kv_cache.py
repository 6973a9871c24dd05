"""Psi's KV cache: the keys and values of every layer, (k, v).

Two layouts, one per way Psi runs its layers (PsiConfig.scan_layers):
- scan_layers: k and v are each one array (num_layers, batch, kv_heads, max_len, head_dim),
  which the layer scan walks; the new tokens' keys/values of all layers are written once,
  after the scan (`write`). XLA keeps the scan's slices and that write free of cache copies.
- unrolled layers: k and v are each a tuple of num_layers arrays (batch, kv_heads, max_len,
  head_dim), one buffer per layer. Each layer writes its new tokens into its own buffer
  (`write_layer`) and then attends over it: the write is in place and the attention's matmuls
  read that buffer, so a decode step moves the cache once, in the attention's reads. (A stacked
  cache here cost a copy of every layer's slice, which XLA:CPU materialises for the matmuls,
  and two copies of the whole cache around the write after the loop, per step.)

The attention (kernels/cached_attention.py) is two batched matmuls over a layer's (batch,
kv_heads, max_len, head_dim) cache, with no copy, transpose or cast of it; the dtype is
kernels.cached_attention.cache_dtype's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from p3sim_jax.kernels.cached_attention import cache_dtype
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.parallel.logical import constrain

LAYER_AXES = ("batch", "act_kv_heads", "length", None)
AXES = ("layers", *LAYER_AXES)


def init(cfg: PsiConfig, batch: int, max_len: int, dtype=None):
  """An empty cache (k, v) for `batch` rows of up to `max_len` tokens, in cfg's layout."""
  shape = (batch, cfg.kv_heads, max_len, cfg.head_dim)
  dt = dtype or cache_dtype(cfg.dtype)
  if cfg.scan_layers:
    return constrain_axes(tuple(jnp.zeros((cfg.num_layers, *shape), dt) for _ in range(2)))
  return constrain_axes(tuple(tuple(jnp.zeros(shape, dt) for _ in range(cfg.num_layers)) for _ in range(2)))


def constrain_axes(cache):
  """The cache sharded by the active logical-axis rules (a no-op without them)."""
  return jax.tree.map(lambda c: constrain(c, AXES[-c.ndim :]), cache)


def repeat_rows(cache, repeats: int):
  """Every row `repeats` times in a row (row-major: r -> r * repeats + [0, repeats))."""
  return constrain_axes(jax.tree.map(lambda c: jnp.repeat(c, repeats, axis=c.ndim - 4), cache))


def layer(cache, i: int):
  """Layer i's (k, v), each (batch, kv_heads, max_len, head_dim), of an unrolled-layout cache."""
  return cache[0][i], cache[1][i]


def _spans(cache_index, b: int, w: int):
  rows = jnp.arange(b)[:, None]
  return rows, cache_index[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :]  # (B, 1), (B, W)


def write(cache, k_new, v_new, cache_index):
  """Stacked layout: k_new/v_new (L, B, W, KV, hd) into the cache at row b's indices
  cache_index[b] + [0, W) (indices past the cache's end are dropped)."""
  _, b, w, _, _ = k_new.shape
  rows, idx = _spans(cache_index, b, w)
  ck, cv = cache
  # advanced indices (rows, idx) around a slice: the update is laid out (B, W, L, KV, hd)
  ck = ck.at[:, rows, :, idx].set(k_new.transpose(1, 2, 0, 3, 4).astype(ck.dtype), mode="drop")
  cv = cv.at[:, rows, :, idx].set(v_new.transpose(1, 2, 0, 3, 4).astype(cv.dtype), mode="drop")
  return constrain_axes((ck, cv))


def write_layer(k_cache, v_cache, k_new, v_new, cache_index):
  """One layer: k_new/v_new (B, W, KV, hd) into k_cache/v_cache (B, KV, S, hd) at row b's
  indices cache_index[b] + [0, W) (indices past the cache's end are dropped)."""
  rows, idx = _spans(cache_index, *k_new.shape[:2])
  # advanced indices (rows, idx) around a slice: the update is laid out (B, W, KV, hd), as k_new
  k_cache = k_cache.at[rows, :, idx].set(k_new.astype(k_cache.dtype), mode="drop")
  v_cache = v_cache.at[rows, :, idx].set(v_new.astype(v_cache.dtype), mode="drop")
  return constrain(k_cache, LAYER_AXES), constrain(v_cache, LAYER_AXES)
