"""Causal attention in query blocks with a hand-written backward pass, for backends without a
fused kernel (the CPU here; "splash" is the TPU path).

Query block i (of `chunk` queries) attends to the key prefix [0, (i + 1) * chunk), so the
masked half of the L x L square is skipped, as in kernels/attention.py's "chunked" path. What
differs is the layout and the backward pass, both chosen for XLA:CPU, where a batched
bf16 x bf16 -> fp32 dot is fast only in canonical form (lhs (..., m, k), rhs (..., k, n);
see matmul.py) and elementwise passes over (chunk x prefix) blocks are bound by memory:

- Scores are computed transposed, S^T = K Q^T of shape (prefix, chunk): every dot of the
  forward and backward pass is then canonical with operands that are only (L, head_dim)
  transposes, never a transpose of a (chunk x prefix) block.
- The forward pass keeps the unnormalised probabilities E^T = exp(S^T - max) in bf16 and
  1 / rowsum; the backward pass reuses them instead of recomputing QK^T and the exp. That
  is FlashAttention's memory/compute trade the other way round: O(L^2) bf16 per layer
  (on CPU memory is plentiful, memory bandwidth is not).

Same maths as jax.nn.dot_product_attention(is_causal=True): fp32 scores, fp32 max and
normaliser, bf16 probabilities into the value matmul. q, k, v: (B, L, H, D), kv heads
already repeated.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from p3sim_jax.kernels.matmul import materialized_transpose


def _mm(a, b):
  return jnp.einsum("bhmk,bhkn->bhmn", a, b, preferred_element_type=jnp.float32)


def _heads_major(x):
  """(B, L, H, D) -> (B, H, L, D), materialised: a plain swapaxes feeding a dot is folded
  into the dot's dimension numbers, which XLA:CPU then runs upcast to fp32. Going through
  (B, L/2, 2, H, D) keeps it a copy (the same trick as matmul.materialized_transpose)."""
  b, length, h, d = x.shape
  if length % 2:
    return jnp.swapaxes(x, 1, 2)
  x = x.reshape(b, length // 2, 2, h, d)
  return jnp.transpose(x, (0, 3, 1, 2, 4)).reshape(b, h, length, d)


def _heads_major_t(x):
  """(B, L, H, D) -> (B, H, D, L), materialised (a folded transpose would make the dot
  that consumes it non-canonical)."""
  return materialized_transpose(jnp.swapaxes(x, 1, 2))


def _scaled(q):
  """q / sqrt(D), scaled in fp32."""
  return (q.astype(jnp.float32) * (1.0 / math.sqrt(q.shape[-1]))).astype(q.dtype)


def _causal_bias(i: int, chunk: int):
  """Block i's causal mask as an additive bias in the transposed layout, (prefix keys,
  chunk queries): 0 where key <= query, -inf above. An add (unlike a select) is fused into
  XLA:CPU's max/exp kernel, and exp(-inf) = 0 masks the probabilities with no second pass.
  Every query sees at least itself, so its max stays finite."""
  stop = (i + 1) * chunk
  q_pos = i * chunk + jnp.arange(chunk)
  return jnp.where(jnp.arange(stop)[:, None] <= q_pos[None, :], 0.0, -jnp.inf)


def _forward(q, k, v, chunk):
  dt = q.dtype
  kh = _heads_major(k)  # (B, H, L, D)
  qt = _heads_major_t(_scaled(q))  # (B, H, D, L)
  vt = _heads_major_t(v)  # (B, H, D, L)
  outs, probs, inv_sums = [], [], []
  for i in range(q.shape[1] // chunk):
    stop, rows = (i + 1) * chunk, slice(i * chunk, (i + 1) * chunk)
    st = _mm(kh[:, :, :stop], qt[..., rows]) + _causal_bias(i, chunk)  # (B, H, stop, c) fp32
    m = jnp.max(st, axis=-2, keepdims=True)  # (B, H, 1, c)
    e32 = jnp.exp(st - m)  # unnormalised P^T
    inv = 1.0 / jnp.sum(e32, axis=-2, keepdims=True)  # (B, H, 1, c)
    e = e32.astype(dt)
    outs.append((_mm(vt[..., :stop], e) * inv).astype(dt))  # O^T block (B, H, D, c)
    probs.append(e)
    inv_sums.append(inv)
  out = jnp.transpose(jnp.concatenate(outs, axis=-1), (0, 3, 1, 2))  # (B, L, H, D)
  return out, (q, k, v, out, probs, inv_sums)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def blockwise_causal_attention(q, k, v, chunk: int):
  """Causal softmax attention (B, L, H, D) -> (B, L, H, D); L must be a multiple of chunk."""
  return _forward(q, k, v, chunk)[0]


def _fwd(q, k, v, chunk):
  return _forward(q, k, v, chunk)


def _bwd(chunk, res, g):
  """With P^T = E^T * inv (inv = 1 / rowsum, per query column):
  dV = P^T dO,  dP^T = V dO^T,  dS^T = P^T * (dP^T - delta),  delta = rowsum(dO * O),
  dK = dS^T (scale Q),  dQ^T = scale K^T dS^T."""
  q, k, v, out, probs, inv_sums = res
  dt = q.dtype
  scale = 1.0 / math.sqrt(q.shape[-1])
  g = g.astype(dt)
  delta = jnp.sum(g.astype(jnp.float32) * out.astype(jnp.float32), axis=-1)  # (B, L, H)
  delta = jnp.swapaxes(delta, 1, 2)[:, :, None, :]  # (B, H, 1, L)
  qh = _heads_major(_scaled(q))  # (B, H, L, D)
  kt = _heads_major_t(k)  # (B, H, D, L)
  vh = _heads_major(v)  # (B, H, L, D)
  gh = _heads_major(g)  # (B, H, L, D)
  gt = _heads_major_t(g)  # (B, H, D, L)
  n = q.shape[1] // chunk
  dk_blocks, dv_blocks = [None] * n, [None] * n
  dq_blocks = []
  for i in range(n):
    stop, rows = (i + 1) * chunk, slice(i * chunk, (i + 1) * chunk)
    e, inv = probs[i], inv_sums[i]  # (B,H,stop,c), (B,H,1,c)
    g_scaled = (gh[:, :, rows] * jnp.swapaxes(inv, -1, -2)).astype(dt)  # dO rows / rowsum
    dv = _mm(e, g_scaled)  # (B, H, stop, D)
    dpt = _mm(vh[:, :, :stop], gt[..., rows])  # (B, H, stop, c)
    dst = (e.astype(jnp.float32) * inv * (dpt - delta[..., rows])).astype(dt)
    dk = _mm(dst, qh[:, :, rows])  # (B, H, stop, D)
    dq_blocks.append(_mm(kt[..., :stop], dst))  # dQ^T block (B,H,D,c)
    for j in range(i + 1):
      blk = slice(j * chunk, (j + 1) * chunk)
      dk_blocks[j] = dk[:, :, blk] if dk_blocks[j] is None else dk_blocks[j] + dk[:, :, blk]
      dv_blocks[j] = dv[:, :, blk] if dv_blocks[j] is None else dv_blocks[j] + dv[:, :, blk]
  dq = jnp.transpose(jnp.concatenate(dq_blocks, axis=-1) * scale, (0, 3, 1, 2))
  # dK from the pre-scaled Q already carries the scale.
  dk = _heads_major(jnp.concatenate(dk_blocks, axis=2))
  dv = _heads_major(jnp.concatenate(dv_blocks, axis=2))
  return dq.astype(dt), dk.astype(dt), dv.astype(dt)


blockwise_causal_attention.defvjp(_fwd, _bwd)
