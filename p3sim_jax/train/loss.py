"""Next-token cross entropy on value tokens, computed in sequence chunks.

Alignment: loss_weights[b, i] weighs token i as a target, predicted from tokens < i, i.e.
from the hidden state at i - 1. So position i predicts token i + 1 with weight w[i + 1];
the last position predicts nothing.

Chunking: the (B, L, vocab) fp32 logits are never materialised. The sequence is cut into
`chunk`-token pieces; each piece's logits are computed, reduced to sums and rematerialised
in the backward pass (jax.checkpoint), so peak memory is O(B * chunk * vocab).

Returned sums (the train step normalises over the whole global batch, so the result is the
same however it is split into microbatches):
  nll       sum_i w_i * (logsumexp_i - logit_i[target])
  z         sum_i w_i * logsumexp_i^2            (z-loss, PaLM; weighted by a coefficient)
  weight    sum_i w_i
  per_type_nll, per_type_weight   (num_token_types,) the same split by the target's type
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from p3sim_jax.kernels.matmul import dense
from p3sim_jax.parallel.logical import constrain


def shift_targets(batch):
  """(targets, weights, target_types) aligned to positions: position i -> token i + 1."""

  def shift(a, fill):
    pad = jnp.full_like(a[:, :1], fill)
    return jnp.concatenate([a[:, 1:], pad], axis=1)

  return (shift(batch["tokens"], 0), shift(batch["loss_weights"].astype(jnp.float32), 0.0), shift(batch["modality"], 0))


def chunked_cross_entropy(h, head, targets, weights, types, num_types: int, chunk: int):
  """h (B, L, D) compute dtype; head (D, V) fp32 param. Returns the sums described above."""
  b, length, d = h.shape
  if chunk <= 0 or length % chunk:
    chunk = length
  n = length // chunk

  @jax.checkpoint
  def piece(hc, tc, wc, mc):
    logits = dense(hc, head, 1, hc.dtype, out_dtype=jnp.float32)
    logits = constrain(logits, ("batch", "length", "act_vocab"))
    lse = jax.nn.logsumexp(logits, axis=-1)
    tgt = jnp.take_along_axis(logits, tc[..., None], axis=-1)[..., 0]
    nll = (lse - tgt) * wc
    onehot = jax.nn.one_hot(mc, num_types, dtype=jnp.float32)
    return {
      "nll": nll.sum(),
      "z": (wc * lse * lse).sum(),
      "weight": wc.sum(),
      "per_type_nll": jnp.einsum("bl,blt->t", nll, onehot),
      "per_type_weight": jnp.einsum("bl,blt->t", wc, onehot),
    }

  def split(a):
    return a.reshape(b, n, chunk, *a.shape[2:]).swapaxes(0, 1)

  def body(acc, xs):
    out = piece(*xs)
    return jax.tree.map(jnp.add, acc, out), None

  zeros = {
    "nll": 0.0,
    "z": 0.0,
    "weight": 0.0,
    "per_type_nll": jnp.zeros(num_types),
    "per_type_weight": jnp.zeros(num_types),
  }
  zeros = jax.tree.map(lambda z: jnp.asarray(z, jnp.float32), zeros)
  if n == 1:
    return piece(h, targets, weights, types)
  sums, _ = jax.lax.scan(body, zeros, (split(h), split(targets), split(weights), split(types)))
  return sums


def reference_cross_entropy(logits, targets, weights):
  """Unchunked weighted mean NLL from full fp32 logits (tests and the sampler's scoring)."""
  lse = jax.nn.logsumexp(logits, axis=-1)
  tgt = jnp.take_along_axis(logits, targets[..., None], axis=-1)[..., 0]
  return ((lse - tgt) * weights).sum() / jnp.maximum(weights.sum(), 1e-9)
