"""The compiled halves of sampling: prefill the evidence, then the decode loop.

    state = prefill(model, arrays, ...)        # one pass over the evidence (in chunks)
    out, state = decode(model, state, ...)     # lax.fori_loop over the values to draw

Both are pure functions of (model, arrays) that run the model's own cached forward pass
(Psi.hidden with a KV cache and a write position per row); p3sim_jax.sampling.sampler jits
them with the model's parameters as arguments (sharded like training) and the graph as a
static argument.
A row's draws depend only on its own key: step j of row r uses fold_in(key[r], j).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from p3sim_jax.model import KVCache, Psi
from p3sim_jax.parallel.logical import constrain
from p3sim_jax.sampling import filters
from p3sim_jax.sampling.plan import SAMPLE, DecodeArrays
from p3sim_jax.sequence import PAD_ID


class DecodeState(NamedTuple):
  cache: KVCache  # Psi's KV cache (model/kv_cache.py), R rows of max_len tokens
  length: jax.Array  # int32 (R,) tokens written per row
  hidden: jax.Array  # (R, d_model) final-normed hidden state of each row's last token


class DecodeOutput(NamedTuple):
  values: jax.Array  # int32 (R, M) drawn vocabulary ids, -1 past a row's last value
  logprobs: jax.Array  # float32 (R, M) log p(value) under the model itself (full vocabulary,
  #   temperature 1, no filters): for scoring futures
  logits: jax.Array | None  # float32 (R, M, value_width) raw logits over each value's range
  starts: jax.Array | None  # int32 (R, M) vocabulary id of logits[..., 0]


def _last_hidden(h, count):
  """h (B, W, d), count (B,) -> h[b, count[b] - 1] (count 0 -> row 0: callers mask it)."""
  idx = jnp.maximum(count - 1, 0)
  return jnp.take_along_axis(h, idx[:, None, None], axis=1)[:, 0]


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


def prefill(model: Psi, a: DecodeArrays, *, cache_len: int, chunk: int) -> DecodeState:
  """Write every row's prefill tokens into a fresh cache."""
  b, n = a.prefill_tokens.shape
  cache = model.init_cache(b, cache_len)
  count = jnp.asarray(a.prefill_count, jnp.int32)
  if n % chunk:
    raise ValueError(f"prefill length {n} must be a multiple of the chunk {chunk}")
  pieces = [
    x.reshape(b, n // chunk, chunk, *x.shape[2:]).swapaxes(0, 1)
    for x in (a.prefill_tokens, a.prefill_positions, a.prefill_modality)
  ]
  # the first chunk sees an empty cache (a static 0): plain causal attention, no cache read
  h, cache = model.hidden(*(p[0] for p in pieces), cache, 0)
  last = _last_hidden(h, jnp.clip(count, 0, chunk))
  if n > chunk:

    def body(carry, xs):
      cache, last = carry
      i, tok, pos, mod = xs
      h, cache = model.hidden(tok, pos, mod, cache, jnp.full((b,), i * chunk, jnp.int32))
      local = count - i * chunk  # the row's last token, if it is in this chunk
      here = (local >= 1) & (local <= chunk)
      last = jnp.where(here[:, None], _last_hidden(h, local), last)
      return (cache, last), None

    (cache, last), _ = jax.lax.scan(body, (cache, last), (jnp.arange(1, n // chunk), *(p[1:] for p in pieces)))
  return DecodeState(cache.constrain(), count, constrain(last, ("batch", "act_embed")))


def repeat_rows(state: DecodeState, num_samples: int) -> DecodeState:
  """Each row's state num_samples times (prompt-major): S futures share one prefill."""
  if num_samples == 1:
    return state
  return DecodeState(
    state.cache.repeat_rows(num_samples),
    jnp.repeat(state.length, num_samples, axis=0),
    constrain(jnp.repeat(state.hidden, num_samples, axis=0), ("batch", "act_embed")),
  )


def decode(
  model: Psi,
  state: DecodeState,
  a: DecodeArrays,
  keys: jax.Array,
  settings: filters.SamplingSettings,
  *,
  k_cap: int,
  value_width: int,
  return_logits: bool,
  progress=None,
) -> tuple[DecodeOutput, DecodeState]:
  """Draw every row's values in plan order. `a` holds the step fields for all R rows.

  progress: optional (every, host_fn): host_fn(j, total) is called every `every` steps
  (a host callback; the loop does not wait for it).
  """
  r, m, _ = a.step_tokens.shape
  num_values = jnp.asarray(a.num_values, jnp.int32)
  fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))

  def body(j, carry):
    cache, length, h, values, logprobs, logits_buf, starts_buf = carry
    lo = jax.lax.dynamic_index_in_dim(a.value_lo, j, axis=1, keepdims=False)
    hi = jax.lax.dynamic_index_in_dim(a.value_hi, j, axis=1, keepdims=False)
    logits, start, lse = range_logits(model, h, lo, hi, value_width)
    cand, ids = filters.filter_candidates(logits, settings, k_cap)
    choice = filters.sample_candidates(fold(keys, j), cand, ids)
    active = j < num_values
    value = jnp.where(active, start + choice, -1).astype(jnp.int32)
    lp = jnp.take_along_axis(logits, choice[:, None], axis=1)[:, 0] - lse
    values = jax.lax.dynamic_update_index_in_dim(values, value, j, axis=1)
    logprobs = jax.lax.dynamic_update_index_in_dim(logprobs, jnp.where(active, lp, 0.0), j, axis=1)
    if return_logits:
      logits_buf = jax.lax.dynamic_update_index_in_dim(logits_buf, logits, j, axis=1)
      starts_buf = jax.lax.dynamic_update_index_in_dim(starts_buf, start.astype(jnp.int32), j, axis=1)

    if progress is not None:
      every, host_fn = progress
      jax.lax.cond(j % every == 0, lambda: jax.debug.callback(host_fn, j, total), lambda: None)

    tok = jax.lax.dynamic_index_in_dim(a.step_tokens, j, axis=1, keepdims=False)
    pos = jax.lax.dynamic_index_in_dim(a.step_positions, j, axis=1, keepdims=False)
    mod = jax.lax.dynamic_index_in_dim(a.step_modality, j, axis=1, keepdims=False)
    cnt = jax.lax.dynamic_index_in_dim(a.step_count, j, axis=1, keepdims=False)
    tok = jnp.where(tok == SAMPLE, jnp.where(active, value, PAD_ID)[:, None], tok)
    hs, cache = model.hidden(tok, pos, mod, cache, length)
    h = jnp.where((cnt > 0)[:, None], _last_hidden(hs, cnt), h)
    return cache, length + cnt, h, values, logprobs, logits_buf, starts_buf

  values = jnp.full((r, m), -1, jnp.int32)
  logprobs = jnp.zeros((r, m), jnp.float32)
  logits_buf = jnp.zeros((r, m, value_width), jnp.float32) if return_logits else None
  starts_buf = jnp.zeros((r, m), jnp.int32) if return_logits else None
  carry = (state.cache, state.length, state.hidden, values, logprobs, logits_buf, starts_buf)
  total = jnp.max(num_values)
  cache, length, h, values, logprobs, logits_buf, starts_buf = jax.lax.fori_loop(0, total, body, carry)
  return DecodeOutput(values, logprobs, logits_buf, starts_buf), DecodeState(cache, length, h)
