"""Causal attention in query blocks with a flash-style backward pass, for backends without a
fused kernel (the CPU here; "splash" is the TPU path).

Query block i (of `chunk` queries) attends to the key prefix [0, (i + 1) * chunk), so the
masked half of the L x L square is skipped, as in attention.py's "chunked" path. What
differs is the backward pass: autodiff of the chunked path keeps every block's fp32
probabilities, transposes them in fp32 and pads each block's dk/dv back to full length; the
custom VJP here keeps only the output and the log-sum-exp per query, recomputes each block's
probabilities from them (FlashAttention's backward), accumulates dk/dv per key block, and
puts every matmul in the canonical batched form (lhs (..., m, k), rhs (..., k, n), bf16 in,
fp32 out) that XLA:CPU runs fastest (see matmul.py).

Same maths as jax.nn.dot_product_attention(is_causal=True): fp32 scores and softmax, bf16
probabilities into the value matmul. q, k, v: (B, L, H, D) with kv heads already repeated.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from p3sim_jax.model.matmul import materialized_transpose


def _mm(a, b):
  return jnp.einsum("bhmk,bhkn->bhmn", a, b, preferred_element_type=jnp.float32)


def _block_mask(i: int, chunk: int, stop: int):
  q_pos = i * chunk + jnp.arange(chunk)
  return jnp.arange(stop)[None, :] <= q_pos[:, None]           # (chunk, stop)


def _scores(qh_i, kt, i, chunk):
  """fp32 masked scores of query block i against its key prefix: (B, H, chunk, stop)."""
  stop = (i + 1) * chunk
  s = _mm(qh_i, kt[..., :stop])
  return jnp.where(_block_mask(i, chunk, stop), s, -jnp.inf)


def _forward(q, k, v, chunk):
  b, length, h, d = q.shape
  dt = q.dtype
  scale = 1.0 / math.sqrt(d)
  qh = (jnp.swapaxes(q, 1, 2).astype(jnp.float32) * scale).astype(dt)    # (B, H, L, D)
  kt = jnp.transpose(k, (0, 2, 3, 1))                                    # (B, H, D, L)
  vh = jnp.swapaxes(v, 1, 2)                                             # (B, H, L, D)
  outs, lses = [], []
  for i in range(length // chunk):
    s = _scores(qh[:, :, i * chunk:(i + 1) * chunk], kt, i, chunk)
    m = jnp.max(s, axis=-1, keepdims=True)
    p = jnp.exp(s - m)
    l = jnp.sum(p, axis=-1, keepdims=True)
    o = _mm(p.astype(dt), vh[:, :, :(i + 1) * chunk]) / l
    outs.append(o.astype(dt))
    lses.append((m + jnp.log(l))[..., 0])
  oh = jnp.concatenate(outs, axis=2)                                     # (B, H, L, D)
  lse = jnp.concatenate(lses, axis=2)                                    # (B, H, L) fp32
  return jnp.swapaxes(oh, 1, 2), (qh, kt, vh, oh, lse)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def blockwise_causal_attention(q, k, v, chunk: int):
  """Causal softmax attention (B, L, H, D) -> (B, L, H, D); L must be a multiple of chunk."""
  return _forward(q, k, v, chunk)[0]


def _fwd(q, k, v, chunk):
  out, res = _forward(q, k, v, chunk)
  return out, res


def _bwd(chunk, res, g):
  qh, kt, vh, oh, lse = res
  dt = qh.dtype
  b, h, length, d = qh.shape
  scale = 1.0 / math.sqrt(d)
  n = length // chunk
  gh = jnp.swapaxes(g, 1, 2).astype(dt)                                  # (B, H, L, D)
  delta = jnp.sum(gh.astype(jnp.float32) * oh.astype(jnp.float32), axis=-1)   # (B, H, L)
  vt = materialized_transpose(vh)  # (B, H, D, L)
  kh = materialized_transpose(kt)  # (B, H, L, D)
  dk_blocks = [jnp.zeros((b, h, chunk, d), jnp.float32) for _ in range(n)]
  dv_blocks = [jnp.zeros((b, h, chunk, d), jnp.float32) for _ in range(n)]
  dq_blocks = []
  for i in range(n):
    rows = slice(i * chunk, (i + 1) * chunk)
    stop = (i + 1) * chunk
    qh_i, g_i = qh[:, :, rows], gh[:, :, rows]
    p = jnp.exp(_scores(qh_i, kt, i, chunk) - lse[:, :, rows, None])   # (B, H, c, stop) fp32
    pb = p.astype(dt)
    dv = _mm(materialized_transpose(pb), g_i)  # (B, H, stop, D)
    dp = _mm(g_i, vt[..., :stop])                                         # (B, H, c, stop)
    ds = (p * (dp - delta[:, :, rows, None])).astype(dt)
    dq_blocks.append(_mm(ds, kh[:, :, :stop]) * scale)
    dk = _mm(materialized_transpose(ds), qh_i)  # (B, H, stop, D)
    for j in range(i + 1):
      blk = slice(j * chunk, (j + 1) * chunk)
      dk_blocks[j] = dk_blocks[j] + dk[:, :, blk]
      dv_blocks[j] = dv_blocks[j] + dv[:, :, blk]
  # qh was pre-scaled: d(q) = scale * d(qh); dk from the scaled q already carries the scale.
  dq = jnp.concatenate(dq_blocks, axis=2)
  dk = jnp.concatenate(dk_blocks, axis=2)
  dv = jnp.concatenate(dv_blocks, axis=2)
  to_blhd = lambda x: jnp.swapaxes(x, 1, 2).astype(dt)
  return to_blhd(dq), to_blhd(dk), to_blhd(dv)


blockwise_causal_attention.defvjp(_fwd, _bwd)
