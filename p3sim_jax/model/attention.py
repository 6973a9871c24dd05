"""Causal self-attention with 4-axis rotary embeddings and an optional KV cache.

Kernels (PsiConfig.attention):
- "xla":     jax.nn.dot_product_attention (bf16 in, fp32 logits and softmax).
- "chunked": queries in blocks of `attention_chunk`, each attending only to its causal key
             prefix: skips the masked half of the square (CPU/GPU without a fused
             kernel), live logits O(chunk * L). Same maths as "xla".
- "blockwise": the same blocks with a custom VJP (blockwise_attention.py): scores
             computed transposed, bf16 probabilities kept for the backward pass, and
             every matmul in the canonical bf16 form XLA:CPU runs fastest.
- "splash":  the Pallas TPU splash kernel (block-sparse causal, never materialises L x L),
             run per shard under shard_map; on a non-TPU backend it runs in Pallas interpret
             mode, which is slow but lets tests check it against "xla".
- "auto":    splash on TPU, blockwise on CPU, chunked elsewhere (xla when L <= attention_chunk).

KV cache (for the sampler): pass `cache=(k, v)` of shape (B, S_max, kv_heads, head_dim) and
`cache_index` (int32 scalar, tokens already written). The new keys/values are written at
[cache_index, cache_index + L) and queries attend to every cached key at or before their own
absolute position. Returns the updated (k, v). Without a cache, attention is plain causal.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx

from p3sim_jax.model import logical
from p3sim_jax.model.blockwise_attention import blockwise_causal_attention
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.layers import param, project
from p3sim_jax.model.logical import target_platform
from p3sim_jax.model.rotary import apply_rotary


def _xla_attention(q, k, v, mask=None):
  if mask is None:
    return jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation="xla")
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")


def _chunked_attention(q, k, v, chunk: int):
  """Causal attention in query blocks that skip fully masked key blocks.

  Query block i attends only to keys [0, (i + 1) * chunk) (a static prefix, so the loop is
  unrolled at trace time), which skips the (n - 1) / 2n of the L x L square above the
  diagonal and keeps the live logits at (chunk x prefix) per block instead of L x L.
  Same maths as "xla" (fp32 logits and softmax)."""
  b, length, h, hd = q.shape
  if length % chunk or length <= chunk:
    return _xla_attention(q, k, v)
  n = length // chunk
  outs = []
  for i in range(n):
    stop = (i + 1) * chunk
    qi = q[:, i * chunk : stop]
    q_pos = i * chunk + jnp.arange(chunk)
    mask = (jnp.arange(stop)[None, :] <= q_pos[:, None])[None, None]  # (1, 1, chunk, stop)
    outs.append(jax.nn.dot_product_attention(qi, k[:, :stop], v[:, :stop], mask=mask, implementation="xla"))
  return jnp.concatenate(outs, axis=1)


def _repeat_kv_heads(q, k, v):
  """Grouped-query attention for kernels that want one key/value head per query head."""
  if k.shape[2] == q.shape[2]:
    return k, v
  rep = q.shape[2] // k.shape[2]
  return jnp.repeat(k, rep, axis=2), jnp.repeat(v, rep, axis=2)


def _blockwise_attention(q, k, v, chunk: int):
  length = q.shape[1]
  if length % chunk or length <= chunk:
    return _xla_attention(q, k, v)
  k, v = _repeat_kv_heads(q, k, v)
  return blockwise_causal_attention(q, k, v, chunk)


@functools.lru_cache(maxsize=16)
def _splash_kernel(num_heads: int, length: int, block: int, interpret: bool):
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as sk
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sm

  block = min(block, length)
  sizes = sk.BlockSizes(
    block_q=block,
    block_kv=block,
    block_kv_compute=block,
    block_q_dkv=block,
    block_kv_dkv=block,
    block_kv_dkv_compute=block,
    block_q_dq=block,
    block_kv_dq=block,
  )
  mask = sm.MultiHeadMask([sm.CausalMask((length, length)) for _ in range(num_heads)])
  return sk.make_splash_mha(mask, block_sizes=sizes, head_shards=1, q_seq_shards=1, interpret=interpret)


def _splash_attention(q, k, v, block: int):
  """Splash kernel per (batch shard, head shard), q pre-scaled (splash does not scale)."""
  interpret = target_platform() != "tpu"
  scale = 1.0 / math.sqrt(q.shape[-1])
  k, v = _repeat_kv_heads(q, k, v)

  def local(q, k, v):  # (b, L, h, hd) per shard
    kernel = _splash_kernel(q.shape[2], q.shape[1], block, interpret)
    qh, kh, vh = (t.swapaxes(1, 2) for t in (q * jnp.asarray(scale, q.dtype), k, v))
    out = jax.vmap(kernel)(qh, kh, vh)
    return out.swapaxes(1, 2).astype(q.dtype)

  ctx = logical.active()
  if ctx is None:
    return local(q, k, v)
  mesh, rules = ctx
  spec = logical.logical_to_spec(("batch", None, "act_heads", None), rules, mesh)
  return jax.shard_map(local, mesh=mesh, in_specs=(spec, spec, spec), out_specs=spec, check_vma=False)(q, k, v)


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

  def kernel_name(self) -> str:
    impl = self.cfg.attention
    if impl == "auto":
      impl = {"tpu": "splash", "cpu": "blockwise"}.get(target_platform(), "chunked")
    return impl

  def qkv(self, x, rope):
    """Rotated, sharding-constrained q (B, L, H, hd) and k, v (B, L, KV, hd); the sampler's
    cached forward pass uses it too."""
    cfg, dt = self.cfg, self.cfg.dtype
    if target_platform() == "cpu":
      # One (embed, H + 2 KV, head_dim) projection instead of three: on CPU one wide dot (and
      # one backward dot for dx instead of three plus two adds) is faster; the parameters
      # stay three arrays, so checkpoints and shardings are the same on every backend.
      w = jnp.concatenate([self.wq[...], self.wk[...], self.wv[...]], axis=1)
      qkv = project(x, w, "bld,dhk->blhk", dt, "qkv_proj")
      q, k, v = jnp.split(qkv, [cfg.num_heads, cfg.num_heads + cfg.kv_heads], axis=2)
    else:
      q = project(x, self.wq[...], "bld,dhk->blhk", dt, "q_proj")
      k = project(x, self.wk[...], "bld,dhk->blhk", dt, "k_proj")
      v = project(x, self.wv[...], "bld,dhk->blhk", dt, "v_proj")
    q = logical.constrain(apply_rotary(q, rope), ("batch", "length", "act_heads", None))
    k = logical.constrain(apply_rotary(k, rope), ("batch", "length", "act_kv_heads", None))
    v = logical.constrain(v, ("batch", "length", "act_kv_heads", None))
    return q, k, v

  def __call__(self, x, rope, cache=None, cache_index=None):
    cfg, dt = self.cfg, self.cfg.dtype
    q, k, v = self.qkv(x, rope)
    new_cache = None
    if cache is not None:
      ck, cv = cache
      start = jnp.asarray(cache_index, jnp.int32)
      ck = jax.lax.dynamic_update_slice(ck, k.astype(ck.dtype), (0, start, 0, 0))
      cv = jax.lax.dynamic_update_slice(cv, v.astype(cv.dtype), (0, start, 0, 0))
      new_cache = (ck, cv)
      q_pos = start + jnp.arange(x.shape[1])
      mask = (jnp.arange(ck.shape[1])[None, :] <= q_pos[:, None])[None, None]
      out = _xla_attention(q, ck.astype(dt), cv.astype(dt), mask=mask)
    else:
      impl = self.kernel_name()
      if impl == "splash":
        out = _splash_attention(q, k, v, cfg.splash_block)
      elif impl == "chunked":
        out = _chunked_attention(q, k, v, cfg.attention_chunk)
      elif impl == "blockwise":
        out = _blockwise_attention(q, k, v, cfg.attention_chunk)
      else:
        out = _xla_attention(q, k, v)
    out = logical.constrain(out.astype(dt), ("batch", "length", "act_heads", None))
    return project(out, self.wo[...], "blhk,hkd->bld", dt, "out_proj"), new_cache
