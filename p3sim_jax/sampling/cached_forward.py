"""Psi's forward pass over a KV cache with a write position per row.

`Psi.__call__(..., cache, cache_index)` takes one scalar cache index for the whole batch.
The sampler needs one per row: prompts of different lengths are right-padded, and a
decode step feeds 1 or 2 tokens depending on the row (a sampled value, plus the next
pointer when a new patch starts). So this module runs the model's own sub-modules (embed,
norms, MLP, head, rotary, projections) on Psi's parameters and re-states only attention:

  row b's W new tokens sit at absolute indices write_index[b] + [0, W). Each query attends
  to the cached keys at indices < write_index[b] and causally to the W new keys; one
  softmax over both. The new keys/values of every layer come out of the layer scan and
  are written into the cache once, after it.

Keeping the cache read-only inside the layer loop and laid out (layers, batch, kv_heads,
length, head_dim) makes a decode step two batched matmuls over each layer's cache with no
copy, transpose or cast of it (the model's layout, (layers, batch, length, kv_heads,
head_dim), costs a transposed fp32 copy of the cache per layer and step on CPU). Keys past
a row's real end hold stale or padding entries; the mask hides them and a later write
overwrites them. The maths is the model's (tests compare against a full forward pass).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from p3sim_jax.model import Psi
from p3sim_jax.model.layers import project
from p3sim_jax.model.logical import constrain
from p3sim_jax.model.rotary import rotary_tables

ACT = ("batch", "length", "act_embed")
CACHE = ("layers", "batch", "act_kv_heads", "length", None)


def cache_dtype(compute_dtype):
  """The compute dtype, except bf16 on CPU: there attention runs on f32 operands anyway (see
  _attend), and bf16 keys/values stored as f32 (exactly) spare a cast copy of the cache per
  layer and step."""
  if jnp.dtype(compute_dtype) == jnp.bfloat16 and jax.default_backend() == "cpu":
    return jnp.dtype(jnp.float32)
  return jnp.dtype(compute_dtype)


def init_cache(model: Psi, batch: int, max_len: int):
  """Empty cache (k, v), each (num_layers, batch, kv_heads, max_len, head_dim)."""
  cfg = model.cfg
  shape = (cfg.num_layers, batch, cfg.kv_heads, max_len, cfg.head_dim)
  dt = cache_dtype(cfg.dtype)
  return constrain_cache((jnp.zeros(shape, dt), jnp.zeros(shape, dt)))


def constrain_cache(cache):
  return tuple(constrain(c, CACHE) for c in cache)


def _attend(q, k_new, v_new, k_cache, v_cache, write_index):
  """q (B, W, H, hd); k_new/v_new (B, W, KV, hd); k_cache/v_cache (B, KV, S, hd).

  Softmax in fp32 over [cached keys < write_index[b]] + [new keys <= the query]; the
  probabilities are cast to the value dtype for the second matmul, and bf16 products use the
  BF16_BF16_F32 dot algorithm, both as jax.nn's xla dot_product_attention does (XLA:CPU has
  no batched bf16 x bf16 -> f32 dot otherwise). Returns (B, W, H, hd) in q's dtype.
  """
  b, w, h, hd = q.shape
  kv = k_new.shape[2]
  qg = q.reshape(b, w, kv, h // kv, hd)
  scale = 1.0 / math.sqrt(hd)
  precision = jax.lax.DotAlgorithmPreset.BF16_BF16_F32 if q.dtype == jnp.bfloat16 else None
  if precision is not None and (k_cache.dtype == jnp.float32 or jax.default_backend() == "cpu"):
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
  seen = jnp.arange(k_cache.shape[2])[None, :] < write_index[:, None]  # (B, S)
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


def write(cache, k_new, v_new, write_index):
  """k_new/v_new (L, B, W, KV, hd) into the cache at row b's indices write_index[b] + [0, W)."""
  _, b, w, _, _ = k_new.shape
  rows = jnp.arange(b)[:, None]
  idx = write_index[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :]  # (B, W)
  ck, cv = cache
  # advanced indices (rows, idx) around a slice: the update is laid out (B, W, L, KV, hd)
  ck = ck.at[:, rows, :, idx].set(k_new.transpose(1, 2, 0, 3, 4).astype(ck.dtype), mode="drop")
  cv = cv.at[:, rows, :, idx].set(v_new.transpose(1, 2, 0, 3, 4).astype(cv.dtype), mode="drop")
  return constrain_cache((ck, cv))


def forward(model: Psi, tokens, positions, modality, cache, write_index, *, fresh: bool = False):
  """tokens/modality (B, W), positions (B, W, 4), write_index (B,) int32.

  Returns final-normed hidden states (B, W, d_model) in the compute dtype and the cache
  with the W new keys/values of every layer written. fresh: nothing before these tokens
  (write_index is 0 for every row): plain causal self-attention over the W tokens with
  jax.nn's xla kernel (the model's own uncached attention), which skips the cache.
  """
  cfg = model.cfg
  dt = cfg.dtype
  write_index = jnp.asarray(write_index, jnp.int32)
  x = model.embed(tokens, positions, modality)
  rope = rotary_tables(positions, cfg.sections, cfg.rope_theta)
  graph, stacked = nnx.split(model.blocks)

  def layer(x, xs):
    state, ck, cv = xs
    blk = nnx.merge(graph, state)
    attn = blk.attn
    q, k, v = attn.qkv(blk.attn_norm(x), rope)
    if fresh:
      out = jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation="xla")
    else:
      out = _attend(q, k, v, ck, cv, write_index)
    out = constrain(out, ("batch", "length", "act_heads", None))
    x = constrain(x + project(out, attn.wo[...], "blhk,hkd->bld", dt, "out_proj"), ACT)
    x = constrain(x + blk.mlp(blk.mlp_norm(x)), ACT)
    return x, (k, v)

  x, (k_new, v_new) = jax.lax.scan(layer, x, (stacked, *cache))
  return model.final_norm(x), write(cache, k_new, v_new, write_index)


def range_logits(model: Psi, h, lo, hi, width: int):
  """Logits restricted to each row's value range.

  h (R, d) hidden states; lo, hi (R,) the [lo, hi) id range of the value to sample;
  width static >= max(hi - lo). Returns (logits (R, width) fp32, -inf outside [lo, hi),
  start (R,): the vocabulary id of column 0, full-vocabulary logsumexp (R,)).
  """
  full = model.logits(h[:, None])[:, 0]  # (R, V) fp32
  v = full.shape[-1]
  start = jnp.clip(lo, 0, v - width)
  ids = start[:, None] + jnp.arange(width)[None, :]
  sliced = jnp.take_along_axis(full, ids, axis=1)
  valid = (ids >= lo[:, None]) & (ids < hi[:, None])
  return jnp.where(valid, sliced, -jnp.inf), start, jax.nn.logsumexp(full, axis=-1)
