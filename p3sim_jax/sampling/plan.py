"""Prompts -> the padded arrays the compiled decode loop walks (NumPy, host side).

A prompt is evidence tokens then a query plan (p3sim_jax.sequence.Prompt): entries whose
token is known (pointers, and optionally known values) and entries marked -1 whose value
the sampler draws from [value_lo, value_hi). Cut the plan at its sampled entries:

  prefill  = evidence + the known entries before the first sampled one
  step j   = [sampled value j] + the known entries up to the next sampled one

Sampling value j uses the hidden state of the last token written before it, so the
decode loop is: sample j, write step j's tokens (usually the value and, when the next
patch starts, its pointer: 2 tokens in one model call), repeat. The last step writes the
last value and any trailing known tokens, so the cache ends holding the whole sequence.

Rows are right-padded: prefill to `prefill_len`, steps to `num_steps` (`count` 0 = no-op),
step width to `width`. Bucketing the padded sizes keeps the number of compiled shapes small.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from p3sim_jax.sequence import PAD_ID, Prompt

SAMPLE = -1  # plan token meaning "draw this value"


class DecodeArrays(NamedTuple):
  prefill_tokens: np.ndarray  # int32 (B, N)
  prefill_positions: np.ndarray  # int32 (B, N, 4)
  prefill_modality: np.ndarray  # int32 (B, N)
  prefill_count: np.ndarray  # int32 (B,) real tokens in the prefill
  step_tokens: np.ndarray  # int32 (B, M, W): SAMPLE at slot 0 = the value just drawn
  step_positions: np.ndarray  # int32 (B, M, W, 4)
  step_modality: np.ndarray  # int32 (B, M, W)
  step_count: np.ndarray  # int32 (B, M) tokens each step writes (0: row finished)
  value_lo: np.ndarray  # int32 (B, M) id range of value j
  value_hi: np.ndarray  # int32 (B, M)
  num_values: np.ndarray  # int32 (B,) values each row draws


class Layout(NamedTuple):
  """Where each row's tokens go, to rebuild full sequences on the host."""

  evidence: list  # per prompt: evidence tokens (N_e,)
  plan_tokens: list  # per prompt: plan tokens (Q,), SAMPLE where drawn
  value_lo: list  # per prompt: (num_values,) lo of each drawn value


def round_up(n: int, multiple: int) -> int:
  multiple = max(int(multiple), 1)
  return max(multiple, -(-int(n) // multiple) * multiple)


def _check_prompt(i: int, p: Prompt, vocab_size: int, num_token_types: int):
  ev, q = p.evidence, p.query
  for name, a, shape in (
    ("evidence.tokens", ev.tokens, (None,)),
    ("evidence.positions", ev.positions, (None, 4)),
    ("evidence.modality", ev.modality, (None,)),
    ("query.tokens", q.tokens, (None,)),
    ("query.positions", q.positions, (None, 4)),
    ("query.modality", q.modality, (None,)),
    ("query.value_lo", q.value_lo, (None,)),
    ("query.value_hi", q.value_hi, (None,)),
  ):
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.integer):
      raise TypeError(f"prompt {i}: {name} must be integers, got {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and a.shape[d] != s for d, s in enumerate(shape)):
      raise ValueError(
        f"prompt {i}: {name} must have shape {tuple('L' if s is None else s for s in shape)}, got {a.shape}"
      )
  if not (len(ev.tokens) == len(ev.positions) == len(ev.modality)):
    raise ValueError(f"prompt {i}: evidence tokens/positions/modality lengths differ")
  n = len(q.tokens)
  if not all(len(a) == n for a in (q.positions, q.modality, q.value_lo, q.value_hi)):
    raise ValueError(f"prompt {i}: query plan fields have different lengths")
  if len(ev.tokens) + n == 0:
    raise ValueError(f"prompt {i} is empty")
  toks = np.concatenate([ev.tokens, q.tokens[q.tokens != SAMPLE]])
  if toks.size and (toks.min() < 0 or toks.max() >= vocab_size):
    raise ValueError(
      f"prompt {i}: token ids must lie in [0, {vocab_size}) (query: -1 = sample), got [{toks.min()}, {toks.max()}]"
    )
  mods = np.concatenate([ev.modality, q.modality])
  if mods.min() < 0 or mods.max() >= num_token_types:
    raise ValueError(f"prompt {i}: modality ids must lie in [0, {num_token_types})")
  if np.concatenate([ev.positions, q.positions]).min() < 0:
    raise ValueError(f"prompt {i}: positions must be >= 0")
  s = q.tokens == SAMPLE
  lo, hi = q.value_lo[s], q.value_hi[s]
  if np.any(lo >= hi) or np.any(lo < 0) or np.any(hi > vocab_size):
    j = int(np.argmax((lo >= hi) | (lo < 0) | (hi > vocab_size)))
    raise ValueError(
      f"prompt {i}: sampled entry {j} has value range [{lo[j]}, {hi[j]}), which must be a "
      f"non-empty range inside [0, {vocab_size})"
    )
  if len(ev.tokens) == 0 and (n == 0 or q.tokens[0] == SAMPLE):
    raise ValueError(f"prompt {i}: the first token must be known (evidence or the first query pointer)")
  if np.any(q.tokens < SAMPLE):
    raise ValueError(f"prompt {i}: query tokens must be ids >= 0 or -1 (sample)")


def build(
  prompts: Sequence[Prompt], *, vocab_size: int, num_token_types: int, length_bucket: int = 128, step_bucket: int = 64
) -> tuple[DecodeArrays, Layout, int]:
  """-> (arrays, layout, value_width): value_width = max(hi - lo) over drawn values."""
  if not prompts:
    raise ValueError("no prompts")
  pre, steps, layout = [], [], Layout([], [], [])
  width, value_width = 1, 1
  for i, p in enumerate(prompts):
    _check_prompt(i, p, vocab_size, num_token_types)
    ev, q = p.evidence, p.query
    drawn = np.flatnonzero(q.tokens == SAMPLE)
    head = drawn[0] if drawn.size else len(q.tokens)
    pre.append(
      (
        np.concatenate([ev.tokens, q.tokens[:head]]),
        np.concatenate([ev.positions, q.positions[:head]]),
        np.concatenate([ev.modality, q.modality[:head]]),
      )
    )
    bounds = np.append(drawn, len(q.tokens))
    row = [(q.tokens[a:b], q.positions[a:b], q.modality[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
    steps.append((row, q.value_lo[drawn], q.value_hi[drawn]))
    width = max([width] + [len(t) for t, _, _ in row])
    if drawn.size:
      value_width = max(value_width, int((q.value_hi[drawn] - q.value_lo[drawn]).max()))
    layout.evidence.append(np.asarray(ev.tokens, np.int32))
    layout.plan_tokens.append(np.asarray(q.tokens, np.int32))
    layout.value_lo.append(np.asarray(q.value_lo[drawn], np.int32))

  b = len(prompts)
  n = round_up(max(len(t) for t, _, _ in pre), length_bucket)
  m = round_up(max(len(r[0]) for r in steps), step_bucket)
  a = DecodeArrays(
    prefill_tokens=np.full((b, n), PAD_ID, np.int32),
    prefill_positions=np.zeros((b, n, 4), np.int32),
    prefill_modality=np.zeros((b, n), np.int32),
    prefill_count=np.zeros(b, np.int32),
    step_tokens=np.full((b, m, width), PAD_ID, np.int32),
    step_positions=np.zeros((b, m, width, 4), np.int32),
    step_modality=np.zeros((b, m, width), np.int32),
    step_count=np.zeros((b, m), np.int32),
    value_lo=np.zeros((b, m), np.int32),
    value_hi=np.ones((b, m), np.int32),
    num_values=np.zeros(b, np.int32),
  )
  for i, ((t, pos, mod), (row, lo, hi)) in enumerate(zip(pre, steps)):
    a.prefill_tokens[i, : len(t)], a.prefill_positions[i, : len(t)], a.prefill_modality[i, : len(t)] = t, pos, mod
    a.prefill_count[i] = len(t)
    a.num_values[i] = len(row)
    a.value_lo[i, : len(lo)], a.value_hi[i, : len(hi)] = lo, hi
    for j, (st, sp, sm) in enumerate(row):
      k = len(st)
      a.step_tokens[i, j, :k], a.step_positions[i, j, :k], a.step_modality[i, j, :k] = st, sp, sm
      a.step_count[i, j] = k
  return a, layout, value_width


def cache_length(a: DecodeArrays, length_bucket: int) -> int:
  """Cache slots: every row's full sequence plus one step of padding writes."""
  total = a.prefill_count + a.step_count.sum(axis=1)
  need = max(int(total.max()), a.prefill_tokens.shape[1]) + a.step_tokens.shape[2]
  return round_up(need, length_bucket)


def assemble(layout: Layout, values: np.ndarray, prompt_of_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Full sequences (evidence + plan with the drawn values): (tokens (R, L) PAD-padded, lengths (R,))."""
  seqs = []
  for r, p in enumerate(prompt_of_row):
    plan = layout.plan_tokens[p].copy()
    drawn = plan == SAMPLE
    plan[drawn] = values[r, : int(drawn.sum())]
    seqs.append(np.concatenate([layout.evidence[p], plan]))
  lengths = np.array([len(s) for s in seqs], np.int32)
  out = np.full((len(seqs), int(lengths.max())), PAD_ID, np.int32)
  for r, s in enumerate(seqs):
    out[r, : len(s)] = s
  return out, lengths
