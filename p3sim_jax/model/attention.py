"""Causal multi-head self-attention with 4-axis rotary embeddings (grouped-query when
num_kv_heads < num_heads):

    q, k, v = x Wq, x Wk, x Wv ;  q, k = rotate(q), rotate(k) ;  out = softmax(q k^T / sqrt(hd)) v Wo

The kernel that computes the softmax attention is PsiConfig.attention, run by
p3sim_jax.kernels (which also owns the projections' backend-specific forms).

With a KV cache (the sampler): `cache` is this layer's LayerCache (model/kv_cache.py), k and
v each (B, KV, S, hd), and `cache_index` says how many tokens each row has in it, (B,)
int32, or the Python int 0 (statically empty: plain causal attention over the new tokens
with the "xla" kernel, the sampler's prefill, which never needs a backward pass; no cache
read). The new tokens attend to their row's cached keys below the index and causally to each
other (their own keys come from the new tokens themselves). The layer first writes the new
tokens' (k, v) into its cache at the row's index (LayerCache.write: in place where the layer
has a buffer of its own, nothing where the cache is stacked and written after the layer
scan; the attention never reads those slots, so this changes nothing computed), and returns
that layer cache and the new tokens' (k, v).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import nnx

from p3sim_jax import kernels
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.kv_cache import LayerCache
from p3sim_jax.model.layers import param, project
from p3sim_jax.model.rotary import apply_rotary
from p3sim_jax.parallel import logical


class Attention(nnx.Module):
  def __init__(self, cfg: PsiConfig, rngs: nnx.Rngs, stack: int | None = None):
    d, h, kv, hd = cfg.d_model, cfg.num_heads, cfg.kv_heads, cfg.head_dim
    std_in = 1 / math.sqrt(d)
    std_out = 1 / math.sqrt(h * hd) / math.sqrt(2 * cfg.num_layers)
    self.wq = param(rngs, (d, h, hd), ("embed", "heads", "head_dim"), std_in, cfg.pdtype, stack)
    self.wk = param(rngs, (d, kv, hd), ("embed", "kv_heads", "head_dim"), std_in, cfg.pdtype, stack)
    self.wv = param(rngs, (d, kv, hd), ("embed", "kv_heads", "head_dim"), std_in, cfg.pdtype, stack)
    self.wo = param(rngs, (h, hd, d), ("heads", "head_dim", "embed"), std_out, cfg.pdtype, stack)
    self.cfg = cfg

  def __call__(self, x, rope, cache: LayerCache | None = None, cache_index=None):
    """x (B, L, d) -> (out (B, L, d), with a cache: (the written layer cache, the new tokens'
    (k, v)); else None)."""
    cfg, dt = self.cfg, self.cfg.dtype
    q, k, v = kernels.qkv_projection(x, self.wq[...], self.wk[...], self.wv[...], dt)
    q = logical.constrain(apply_rotary(q, rope), ("batch", "length", "act_heads", None))
    k = logical.constrain(apply_rotary(k, rope), ("batch", "length", "act_kv_heads", None))
    v = logical.constrain(v, ("batch", "length", "act_kv_heads", None))
    empty = isinstance(cache_index, int) and cache_index == 0
    if cache is not None:
      cache = cache.write(k, v, jnp.zeros(x.shape[:1], jnp.int32) if empty else cache_index)
    if cache is None:
      out = kernels.causal_attention(q, k, v, cfg.attention, chunk=cfg.attention_chunk, splash_block=cfg.splash_block)
    elif empty:
      out = kernels.causal_attention(q, k, v, "xla", chunk=cfg.attention_chunk, splash_block=cfg.splash_block)
    else:
      out = kernels.cached_attention(q, k, v, cache.k, cache.v, cache_index)
    out = logical.constrain(out.astype(dt), ("batch", "length", "act_heads", None))
    new = None if cache is None else (cache, (k, v))
    return project(out, self.wo[...], "blhk,hkd->bld", dt, "out_proj"), new
