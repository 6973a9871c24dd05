"""Psi's KV cache: the keys and values of every layer, one type whatever the layout.

`KVCache` holds k and v in one of two layouts, one per way Psi runs its layers
(PsiConfig.scan_layers; `KVCache.init` picks it):
- stacked (scan_layers): k and v are each one array (num_layers, batch, kv_heads, max_len,
  head_dim), which the layer scan walks (`layers()`); the new tokens' keys/values of all
  layers are written once, after the scan (`write`). XLA keeps the scan's slices and that
  write free of cache copies.
- one buffer per layer (unrolled layers): k and v are each a tuple of num_layers arrays
  (batch, kv_heads, max_len, head_dim). Each layer writes its new tokens into its own buffer
  and then attends over it: the write is in place and the attention's matmuls read that
  buffer, so a decode step moves the cache once, in the attention's reads. (A stacked cache
  here cost a copy of every layer's slice, which XLA:CPU materialises for the matmuls, and
  two copies of the whole cache around the write after the loop, per step.)

A layer sees a `LayerCache` (`layer(i)`, or a slice of `layers()` in the scan): its (batch,
kv_heads, max_len, head_dim) k and v, and whether it writes its new tokens there itself
(`LayerCache.write`), so the attention does the same whatever the layout. Both types are JAX
pytrees (the layout is in the tree structure), usable under jit, scan and fori_loop.

The attention (kernels/cached_attention.py) is two batched matmuls over a layer's cache,
with no copy, transpose or cast of it; the dtype is kernels.cached_attention.cache_dtype's.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from p3sim_jax.kernels.cached_attention import cache_dtype
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.parallel.logical import constrain

LAYER_AXES = ("batch", "act_kv_heads", "length", None)
AXES = ("layers", *LAYER_AXES)


def _spans(cache_index, b: int, w: int):
  rows = jnp.arange(b)[:, None]
  return rows, cache_index[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :]  # (B, 1), (B, W)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LayerCache:
  """One layer's keys and values, each (batch, kv_heads, max_len, head_dim).

  in_place: the buffers are this layer's own (unrolled layers), and `write` puts the new
  tokens into them, in place, before the layer attends; otherwise they are a slice of a
  stacked cache that a layer scan walks, and `write` leaves them as they are (KVCache.write
  writes every layer's new tokens after the scan; the attention never reads those slots)."""

  k: jax.Array
  v: jax.Array
  in_place: bool = dataclasses.field(metadata=dict(static=True))

  def write(self, k_new, v_new, cache_index) -> LayerCache:
    """k_new/v_new (B, W, KV, hd) at row b's indices cache_index[b] + [0, W) (indices past the
    cache's end are dropped), when the buffers are this layer's own."""
    if not self.in_place:
      return self
    rows, idx = _spans(cache_index, *k_new.shape[:2])
    # advanced indices (rows, idx) around a slice: the update is laid out (B, W, KV, hd), as k_new
    k = self.k.at[rows, :, idx].set(k_new.astype(self.k.dtype), mode="drop")
    v = self.v.at[rows, :, idx].set(v_new.astype(self.v.dtype), mode="drop")
    return LayerCache(constrain(k, LAYER_AXES), constrain(v, LAYER_AXES), True)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KVCache:
  """Every layer's keys and values: each of k, v one (num_layers, B, KV, S, hd) array
  (stacked) or a tuple of num_layers (B, KV, S, hd) arrays (one buffer per layer)."""

  k: jax.Array | tuple[jax.Array, ...]
  v: jax.Array | tuple[jax.Array, ...]

  @classmethod
  def init(cls, cfg: PsiConfig, batch: int, max_len: int, dtype=None) -> KVCache:
    """An empty cache for `batch` rows of up to `max_len` tokens, in cfg's layout."""
    shape = (batch, cfg.kv_heads, max_len, cfg.head_dim)
    dt = dtype or cache_dtype(cfg.dtype)
    if cfg.scan_layers:
      return cls(*(jnp.zeros((cfg.num_layers, *shape), dt) for _ in range(2))).constrain()
    return cls(*(tuple(jnp.zeros(shape, dt) for _ in range(cfg.num_layers)) for _ in range(2))).constrain()

  @property
  def stacked(self) -> bool:
    return not isinstance(self.k, tuple)

  @property
  def num_layers(self) -> int:
    return self.k.shape[0] if self.stacked else len(self.k)

  def check(self, cfg: PsiConfig) -> None:
    """The cache must be in the layout init gives for cfg (Psi runs its layers one way)."""
    if cfg.scan_layers:
      want = "one (L, B, KV, S, hd) array"
      ok = all(getattr(part, "ndim", None) == 5 for part in (self.k, self.v))
    else:
      want = f"a tuple of {cfg.num_layers} (B, KV, S, hd) arrays"
      ok = all(
        isinstance(part, tuple) and len(part) == cfg.num_layers and all(getattr(a, "ndim", None) == 4 for a in part)
        for part in (self.k, self.v)
      )
    if not ok:
      raise ValueError(f"hidden: the cache must be (k, v), each {want} (the layout init_cache gives for this config)")

  def layer(self, i: int) -> LayerCache:
    """Layer i's keys and values (B, KV, S, hd); with one buffer per layer, layer i writes it."""
    return LayerCache(self.k[i], self.v[i], in_place=not self.stacked)

  def layers(self) -> LayerCache:
    """All layers as one LayerCache with a leading layer axis, for a layer scan to slice
    (stacked layout only: the scan writes nothing; `write` follows it)."""
    if not self.stacked:
      raise ValueError("layers(): a cache with one buffer per layer is read with layer(i)")
    return LayerCache(self.k, self.v, in_place=False)

  def with_layers(self, layers) -> KVCache:
    """The cache made of `layers` (num_layers LayerCaches, as layer(i) gave and the layers
    wrote them), in this cache's layout."""
    k, v = tuple(c.k for c in layers), tuple(c.v for c in layers)
    if self.stacked:
      k, v = jnp.stack(k), jnp.stack(v)
    return KVCache(k, v).constrain()

  def write(self, k_new, v_new, cache_index) -> KVCache:
    """Every layer's new tokens, k_new/v_new (L, B, W, KV, hd), at row b's indices
    cache_index[b] + [0, W) (indices past the cache's end are dropped)."""
    if not self.stacked:
      return self.with_layers([self.layer(i).write(k_new[i], v_new[i], cache_index) for i in range(self.num_layers)])
    _, b, w, _, _ = k_new.shape
    rows, idx = _spans(cache_index, b, w)
    # advanced indices (rows, idx) around a slice: the update is laid out (B, W, L, KV, hd)
    ck = self.k.at[:, rows, :, idx].set(k_new.transpose(1, 2, 0, 3, 4).astype(self.k.dtype), mode="drop")
    cv = self.v.at[:, rows, :, idx].set(v_new.transpose(1, 2, 0, 3, 4).astype(self.v.dtype), mode="drop")
    return KVCache(ck, cv).constrain()

  def constrain(self) -> KVCache:
    """The cache sharded by the active logical-axis rules (a no-op without them)."""
    return jax.tree.map(lambda c: constrain(c, AXES[-c.ndim :]), self)

  def repeat_rows(self, repeats: int) -> KVCache:
    """Every row `repeats` times in a row (row-major: r -> r * repeats + [0, repeats))."""
    return jax.tree.map(lambda c: jnp.repeat(c, repeats, axis=c.ndim - 4), self).constrain()
