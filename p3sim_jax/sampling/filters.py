"""Sampling filters over one value range: temperature, top-k, top-p (nucleus) and greedy.

Order (as in common LM samplers): divide by the temperature, keep the k most likely ids,
then keep the smallest most-likely prefix of those whose renormalised mass reaches p.
Greedy (or temperature <= 0) keeps only the most likely id.

Every setting is a per-row array traced into the compiled decode loop, so a new
temperature / top-p / top-k / greedy choice does not recompile. The only static number
is `k_cap`, how many candidates `lax.top_k` extracts per step: the filters run on those
candidates instead of sorting the whole range (64000 ids in the paper's vocabulary).
The result is exact whenever every row's top_k <= k_cap; `candidate_cap` picks the
smallest power of two that guarantees that (or the whole range when top-k is off).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

NEG_INF = -jnp.inf


class SamplingSettings(NamedTuple):
  """Per-call settings; each field a scalar (all rows) or a per-row sequence.

  temperature: > 0, or <= 0 for greedy. top_k: keep the k most likely ids, <= 0 disables.
  top_p: nucleus mass in (0, 1], 1 disables. greedy: argmax (ties: the lowest id).
  The defaults are the paper's inference settings (supplementary, "Inference settings").
  """

  temperature: float | np.ndarray = 1.0
  top_k: int | np.ndarray = 1000
  top_p: float | np.ndarray = 0.9
  greedy: bool | np.ndarray = False


PAPER = SamplingSettings()
GREEDY = SamplingSettings(temperature=0.0, top_k=1, top_p=1.0, greedy=True)


def settings_arrays(settings: SamplingSettings, rows: int) -> SamplingSettings:
  """Validated settings as per-row NumPy arrays of shape (rows,) (what the decode loop takes)."""

  def per_row(name, value, dtype):
    a = np.asarray(value)
    if a.ndim == 0:
      a = np.full((rows,), a)
    if a.shape != (rows,):
      raise ValueError(f"sampling setting {name} must be a scalar or have shape ({rows},), got {a.shape}")
    if not np.all(np.isfinite(a.astype(np.float64))):
      raise ValueError(f"sampling setting {name} must be finite, got {a}")
    return a.astype(dtype)

  t = per_row("temperature", settings.temperature, np.float32)
  k = per_row("top_k", settings.top_k, np.float64)
  if np.any(k != np.round(k)):
    raise ValueError(f"top_k must be integers, got {settings.top_k}")
  p = per_row("top_p", settings.top_p, np.float32)
  if np.any((p <= 0) | (p > 1)):
    raise ValueError(f"top_p must lie in (0, 1], got {settings.top_p}")
  g = per_row("greedy", settings.greedy, bool) | (t <= 0)
  return SamplingSettings(t, k.astype(np.int32), p, g)


def candidate_cap(settings: SamplingSettings, range_width: int) -> int:
  """Static candidate count that makes the filters exact for these settings."""
  k = np.asarray(settings.top_k)
  greedy = np.asarray(settings.greedy)
  if np.all(greedy):
    return 1
  k = k[~greedy]
  if np.any(k <= 0) or np.any(k >= range_width):
    return int(range_width)
  return int(min(range_width, 1 << int(np.ceil(np.log2(max(int(k.max()), 1))))))


def filter_candidates(logits: jax.Array, settings: SamplingSettings, k_cap: int):
  """logits (R, V) fp32, -inf outside the allowed range -> (cand_logits (R, k_cap), cand_ids (R, k_cap)).

  cand_ids are the k_cap most likely ids in descending order (ties: lower id first);
  cand_logits are the temperature-scaled logits of the ids the filters keep, -inf elsewhere.
  Sampling from softmax(cand_logits) is sampling from the filtered distribution.
  """
  vals, ids = jax.lax.top_k(logits, k_cap)
  rank = jnp.arange(k_cap)[None, :]
  greedy = jnp.asarray(settings.greedy)[:, None]
  temp = jnp.where(greedy, 1.0, jnp.asarray(settings.temperature, jnp.float32)[:, None])
  scaled = vals / temp
  top_k = jnp.asarray(settings.top_k)[:, None]
  keep = jnp.isfinite(vals) & ((top_k <= 0) | (rank < top_k))
  keep &= ~greedy | (rank == 0)
  probs = jax.nn.softmax(jnp.where(keep, scaled, NEG_INF), axis=-1)
  mass_before = jnp.cumsum(probs, axis=-1) - probs
  top_p = jnp.asarray(settings.top_p, jnp.float32)[:, None]
  keep &= (top_p >= 1.0) | (mass_before < top_p) | (rank == 0)
  return jnp.where(keep, scaled, NEG_INF), ids


def filter_logits(logits: jax.Array, settings: SamplingSettings) -> jax.Array:
  """Reference form over the whole last axis: (R, V) -> (R, V) scaled logits, -inf where dropped."""
  r, v = logits.shape
  cand, ids = filter_candidates(logits, settings, v)
  return jnp.full_like(cand, NEG_INF).at[jnp.arange(r)[:, None], ids].set(cand)


def sample_candidates(keys: jax.Array, cand_logits: jax.Array, cand_ids: jax.Array) -> jax.Array:
  """One id per row from softmax(cand_logits); keys (R,) typed PRNG keys, one per row."""
  choice = jax.vmap(jax.random.categorical)(keys, cand_logits)
  return jnp.take_along_axis(cand_ids, choice[:, None], axis=1)[:, 0]
