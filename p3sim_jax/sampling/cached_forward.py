"""Psi's forward pass over a KV cache with a write position per row.

`Psi.__call__(..., cache, cache_index)` takes one scalar cache index for the whole batch.
The sampler needs one per row: prompts of different lengths are right-padded, and a
decode step feeds 1 or 2 tokens depending on the row (a sampled value, plus the next
pointer when a new patch starts). So this module runs the model's own sub-modules (embed,
norms, MLP, head, rotary) on Psi's parameters and re-states only the cached attention:

  row b's W new tokens sit at absolute indices write_index[b] + [0, W); their keys and
  values are written there, then each query attends to the row's keys at indices <= its own.

Keys past a row's real end hold stale or padding entries; causality hides them and the
next write overwrites them. The cache layout is Psi.init_cache's: (k, v), each
(num_layers, batch, max_len, kv_heads, head_dim) in the compute dtype. The maths is the
model's (tests compare against a full forward pass); the layer loop carries the whole
cache and updates it in place, so a decode step costs no cache copy.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from p3sim_jax.model import Psi
from p3sim_jax.model.layers import project
from p3sim_jax.model.logical import constrain
from p3sim_jax.model.rotary import apply_rotary, rotary_angles

ACT = ("batch", "length", "act_embed")
CACHE = ("layers", "batch", "length", "act_kv_heads", None)


def constrain_cache(cache):
  return tuple(constrain(c, CACHE) for c in cache)


def _attend(q, keys, values, q_index):
  """q (B, W, H, hd); keys/values (B, S, KV, hd); q_index (B, W) absolute query indices."""
  s = keys.shape[1]
  mask = (jnp.arange(s)[None, None, :] <= q_index[:, :, None])[:, None]     # (B, 1, W, S)
  return jax.nn.dot_product_attention(q, keys, values, mask=mask, implementation="xla")


def forward(model: Psi, tokens, positions, modality, cache, write_index):
  """tokens/modality (B, W), positions (B, W, 4), write_index (B,) int32.

  Returns final-normed hidden states (B, W, d_model) in the compute dtype and the cache
  with the W new keys/values of every layer written.
  """
  cfg = model.cfg
  dt = cfg.dtype
  b, w = tokens.shape
  write_index = jnp.asarray(write_index, jnp.int32)
  q_index = write_index[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :]
  rows = jnp.arange(b)[:, None]
  x = model.embed(tokens, positions, modality)
  angles = rotary_angles(positions, cfg.sections, cfg.rope_theta)
  graph, stacked = nnx.split(model.blocks)

  def layer(carry, xs):
    x, ck, cv = carry
    state, i = xs
    blk = nnx.merge(graph, state)
    attn = blk.attn
    h = blk.attn_norm(x)
    q = project(h, attn.wq[...], "bld,dhk->blhk", dt, "q_proj")
    k = project(h, attn.wk[...], "bld,dhk->blhk", dt, "k_proj")
    v = project(h, attn.wv[...], "bld,dhk->blhk", dt, "v_proj")
    q = constrain(apply_rotary(q, angles), ("batch", "length", "act_heads", None))
    k = constrain(apply_rotary(k, angles), ("batch", "length", "act_kv_heads", None))
    v = constrain(v, ("batch", "length", "act_kv_heads", None))
    ck = ck.at[i, rows, q_index].set(k.astype(ck.dtype), mode="drop")
    cv = cv.at[i, rows, q_index].set(v.astype(cv.dtype), mode="drop")
    ck, cv = constrain_cache((ck, cv))
    out = _attend(q, ck[i].astype(dt), cv[i].astype(dt), q_index)
    out = constrain(out.astype(dt), ("batch", "length", "act_heads", None))
    x = constrain(x + project(out, attn.wo[...], "blhk,hkd->bld", dt, "out_proj"), ACT)
    x = constrain(x + blk.mlp(blk.mlp_norm(x)), ACT)
    return (x, ck, cv), None

  ck, cv = cache
  (x, ck, cv), _ = jax.lax.scan(layer, (x, ck, cv), (stacked, jnp.arange(cfg.num_layers)))
  return model.final_norm(x), (ck, cv)


def range_logits(model: Psi, h, lo, hi, width: int):
  """Logits restricted to each row's value range.

  h (R, d) hidden states; lo, hi (R,) the [lo, hi) id range of the value to sample;
  width static >= max(hi - lo). Returns (logits (R, width) fp32, -inf outside [lo, hi),
  start (R,): the vocabulary id of column 0, full-vocabulary logsumexp (R,)).
  """
  full = model.logits(h[:, None])[:, 0]                        # (R, V) fp32
  v = full.shape[-1]
  start = jnp.clip(lo, 0, v - width)
  ids = start[:, None] + jnp.arange(width)[None, :]
  sliced = jnp.take_along_axis(full, ids, axis=1)
  valid = (ids >= lo[:, None]) & (ids < hi[:, None])
  return jnp.where(valid, sliced, -jnp.inf), start, jax.nn.logsumexp(full, axis=-1)
