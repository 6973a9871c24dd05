"""Inference prompts: evidence blocks, then a query plan the sampler walks.

The sampler never samples a pointer. For each queried patch it writes the pointer itself,
then samples that patch's n_codes values, each restricted to its code position's id range.
`QueryPlan` lays this out as flat arrays, one entry per token to append:

  tokens[i]    the pointer id to write, or -1 where a value must be sampled
  value_lo/hi  for value entries, the [lo, hi) id range to sample from (0, 0 on pointers)
  positions, modality   the (x, y, t, c) and token type of entry i, known in advance
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from p3sim_jax.sequence.serialize import Segment, TokenSequence, _flatten, serialize_blocks
from p3sim_jax.sequence.vocabulary import Vocabulary


class QueryPlan(NamedTuple):
  tokens: np.ndarray  # int32 (Q,) pointer ids; -1 at value entries
  positions: np.ndarray  # int32 (Q, 4)
  modality: np.ndarray  # int32 (Q,) token types
  value_lo: np.ndarray  # int32 (Q,)
  value_hi: np.ndarray  # int32 (Q,)


class Prompt(NamedTuple):
  evidence: TokenSequence  # loss_weights are irrelevant at inference (zeros)
  query: QueryPlan


def build_prompt(vocab: Vocabulary, evidence: Sequence[Segment], queries: Sequence[Segment]) -> Prompt:
  """Evidence segments (with codes) in order, then the query segments' pointers in order.

  A query Segment needs modality, slot and order/keep (its codes are ignored): e.g. the
  depth of slot 1 in a random order, `Segment("depth", 1, order=rng.permutation(P))`.
  """
  ev = serialize_blocks(vocab, *_flatten(vocab, evidence, need_codes=True))
  ev = ev._replace(loss_weights=np.zeros_like(ev.loss_weights))
  pointers_only = [Segment(q.modality, q.slot, None, q.order, q.keep, supervised=False) for q in queries]
  m, s, p, _, sup = _flatten(vocab, pointers_only, need_codes=False)
  q = serialize_blocks(vocab, m, s, p, np.zeros((m.shape[0], vocab.max_codes), np.int64), sup)
  is_value = q.modality % 2 == 0
  code = q.positions[:, 3] - vocab.np_channel_base[(q.modality - 1) // 2] - 1
  lo = np.where(is_value, vocab.np_value_base[(q.modality - 1) // 2, np.maximum(code, 0)], 0)
  hi = np.where(is_value, lo + vocab.np_codebook[(q.modality - 1) // 2], 0)
  tokens = np.where(is_value, -1, q.tokens).astype(np.int32)
  return Prompt(ev, QueryPlan(tokens, q.positions, q.modality, lo.astype(np.int32), hi.astype(np.int32)))
