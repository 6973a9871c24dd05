"""Attention of W new tokens over a KV cache with a write position per row (sampling).

Row b's W new tokens sit at absolute indices cache_index[b] + [0, W). Each query attends to
the cached keys at indices < cache_index[b] and causally to the W new keys; one softmax
over both. The cache is only read here, and only below each row's index: the caller may
already have written the new keys/values there (Psi's layers do, in place, before they
attend), which changes nothing computed. It is laid out (B, KV, S, hd) per layer, so a
decode step is two batched matmuls over each layer's cache with no copy, transpose or cast
of it. Keys past a row's real end hold stale or padding entries; the mask hides them and a
later write overwrites them.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from p3sim_jax.kernels import backend


def cache_dtype(compute_dtype):
  """The KV cache's dtype: the compute dtype, except bf16 on CPU, where attention runs on f32
  operands anyway (see cached_attention), and bf16 keys/values stored as f32 (exactly) spare
  a cast copy of the cache per layer and step."""
  if jnp.dtype(compute_dtype) == jnp.bfloat16 and backend.platform() == "cpu":
    return jnp.dtype(jnp.float32)
  return jnp.dtype(compute_dtype)


def cached_attention(q, k_new, v_new, k_cache, v_cache, cache_index):
  """q (B, W, H, hd); k_new/v_new (B, W, KV, hd); k_cache/v_cache (B, KV, S, hd); cache_index (B,).

  Softmax in fp32 over [cached keys < cache_index[b]] + [new keys <= the query]; the
  probabilities are cast to the value dtype for the second matmul, and bf16 products use the
  BF16_BF16_F32 dot algorithm, both as jax.nn's xla dot_product_attention does (XLA:CPU has
  no batched bf16 x bf16 -> f32 dot otherwise). Returns (B, W, H, hd) in q's dtype.
  """
  b, w, h, hd = q.shape
  kv = k_new.shape[2]
  qg = q.reshape(b, w, kv, h // kv, hd)
  scale = 1.0 / math.sqrt(hd)
  precision = jax.lax.DotAlgorithmPreset.BF16_BF16_F32 if q.dtype == jnp.bfloat16 else None
  if precision is not None and (k_cache.dtype == jnp.float32 or backend.platform() == "cpu"):
    # XLA:CPU runs some of these batched bf16 dots (inside loops) with a kernel that has no
    # bf16 x bf16 -> f32 form; the same numbers come from f32 operands (bf16 products are
    # exact in f32), which is also what the preset lowers to there. The CPU cache is f32
    # already (cache_dtype), so only q and the W new keys/values are converted.
    def dot(spec, x, y):
      return jnp.einsum(spec, x.astype(jnp.float32), y.astype(jnp.float32))
  else:

    def dot(spec, x, y):
      return jnp.einsum(spec, x, y.astype(x.dtype), precision=precision, preferred_element_type=jnp.float32)

  s_cache = dot("bwkrd,bksd->bkrws", qg, k_cache) * scale
  s_new = dot("bwkrd,bvkd->bkrwv", qg, k_new) * scale
  seen = jnp.arange(k_cache.shape[2])[None, :] < cache_index[:, None]  # (B, S)
  s_cache = jnp.where(seen[:, None, None, None, :], s_cache, -jnp.inf)
  causal = jnp.arange(w)[None, :] <= jnp.arange(w)[:, None]  # (W, W)
  s_new = jnp.where(causal, s_new, -jnp.inf)
  m = jnp.maximum(s_cache.max(-1, keepdims=True), s_new.max(-1, keepdims=True))
  p_cache, p_new = jnp.exp(s_cache - m), jnp.exp(s_new - m)
  denom = p_cache.sum(-1, keepdims=True) + p_new.sum(-1, keepdims=True)
  dt = v_new.dtype
  out = dot("bkrws,bksd->bwkrd", (p_cache / denom).astype(dt), v_cache)
  out += dot("bkrwv,bvkd->bwkrd", (p_new / denom).astype(dt), v_new)
  return out.reshape(b, w, h, hd).astype(q.dtype)
