"""Code grids <-> pointer-value token sequences.

`serialize_blocks` is the vectorised core (flat arrays of patch blocks in sequence order;
the training pipeline calls it directly). `serialize` is the readable front end over
`Segment`s (one modality in one frame slot: its code grid, a patch order, a keep mask).
`parse` inverts both. Every function is NumPy only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from p3sim_jax.sequence.vocabulary import PAD_ID, Vocabulary


class TokenSequence(NamedTuple):
  """One sequence; the batch dict stacks these fields (see docs/interfaces.md)."""

  tokens: np.ndarray  # int32 (L,) vocabulary ids
  positions: np.ndarray  # int32 (L, 4) (x, y, t, c)
  modality: np.ndarray  # int32 (L,) token type id, [0, num_token_types)
  loss_weights: np.ndarray  # float32 (L,) weight of token i as a target


def serialize_blocks(
  vocab: Vocabulary,
  modality: np.ndarray,
  slot: np.ndarray,
  patch: np.ndarray,
  codes: np.ndarray,
  supervised: np.ndarray,
  *,
  check: bool = True,
) -> TokenSequence:
  """Blocks (pointer, value_0..value_{n-1}) for N patches given in sequence order.

  modality (N,) index into vocab.modalities; slot (N,) frame slot (flow: the slot it flows
  into); patch (N,) raster patch index; codes (N, >= max n_codes) int, columns beyond a
  modality's n_codes ignored; supervised (N,) bool: whether the block's values are targets
  (pointers never are).
  """
  modality = np.asarray(modality, np.int64)
  slot = np.asarray(slot, np.int64)
  patch = np.asarray(patch, np.int64)
  codes = np.asarray(codes)
  n = modality.shape[0]
  if not (slot.shape == patch.shape == (n,)) or codes.ndim != 2 or codes.shape[0] != n:
    raise ValueError(
      f"serialize_blocks: modality/slot/patch must be (N,) and codes (N, C); got "
      f"{modality.shape}, {slot.shape}, {patch.shape}, {codes.shape}"
    )
  if codes.shape[1] < vocab.max_codes:
    codes = np.pad(codes, ((0, 0), (0, vocab.max_codes - codes.shape[1])))
  n_codes = vocab.np_n_codes[modality]
  if check and n:
    if modality.min() < 0 or modality.max() >= len(vocab.modalities):
      raise ValueError("serialize_blocks: modality index out of range")
    if patch.min() < 0 or patch.max() >= vocab.num_patches:
      raise ValueError(f"serialize_blocks: patch index outside [0, {vocab.num_patches})")
    first = vocab.np_first_slot[modality]
    if np.any(slot < first) or slot.max() >= vocab.max_frames:
      raise ValueError(f"serialize_blocks: frame slot outside its modality's range (max_frames {vocab.max_frames})")
    used = np.arange(codes.shape[1])[None, :] < n_codes[:, None]
    bad = used & ((codes < 0) | (codes >= vocab.np_codebook[modality][:, None]))
    if bad.any():
      i = int(np.argwhere(bad)[0, 0])
      m = vocab.modalities[modality[i]]
      raise ValueError(
        f"serialize_blocks: {m} code {codes[i, : n_codes[i]].tolist()} of patch {patch[i]} "
        f"slot {slot[i]} outside [0, {vocab.specs[m].codebook_size})"
      )

  block_len = 1 + n_codes
  ends = np.cumsum(block_len)
  length = int(ends[-1]) if n else 0
  entry = np.repeat(np.arange(n), block_len)  # which block each token belongs to
  within = np.arange(length) - (ends - block_len)[entry]  # 0 = pointer, 1 + j = code j
  is_ptr = within == 0
  code_j = np.maximum(within - 1, 0)
  m_tok = modality[entry]
  ptr_ids = vocab.np_pointer_base[modality] + (slot - vocab.np_first_slot[modality]) * vocab.num_patches + patch
  val_ids = vocab.np_value_base[m_tok, code_j] + codes[entry, code_j]
  tokens = np.where(is_ptr, ptr_ids[entry], val_ids).astype(np.int32)

  positions = np.empty((length, 4), np.int32)
  p_tok = patch[entry]
  positions[:, 0] = p_tok % vocab.grid
  positions[:, 1] = p_tok // vocab.grid
  positions[:, 2] = slot[entry]
  positions[:, 3] = vocab.np_channel_base[m_tok] + within
  token_type = (1 + 2 * m_tok + (~is_ptr)).astype(np.int32)
  weights = ((~is_ptr) & np.asarray(supervised, bool)[entry]).astype(np.float32)
  return TokenSequence(tokens, positions, token_type, weights)


@dataclasses.dataclass
class Segment:
  """One (modality, frame slot) of a sequence.

  codes: (Hp, Wp, n_codes) or (P, n_codes) code grid of the frame (may be None for query
    segments of a prompt). order: (P,) permutation (sequence order of patches); None = raster.
  keep: (Hp, Wp) or (P,) bool, which patches appear; None = all. The segment's patches are
    `order` filtered by `keep`. supervised: None = the config's rule (slot >= unsupervised_slots).
  """

  modality: str
  slot: int
  codes: np.ndarray | None = None
  order: np.ndarray | None = None
  keep: np.ndarray | None = None
  supervised: bool | None = None

  def patches(self, vocab: Vocabulary) -> np.ndarray:
    p = vocab.num_patches
    order = np.arange(p) if self.order is None else np.asarray(self.order).ravel()
    if self.order is not None and (order.shape != (p,) or not np.array_equal(np.sort(order), np.arange(p))):
      raise ValueError(f"{self.modality} slot {self.slot}: order must be a permutation of {p} patches")
    if self.keep is None:
      return order
    keep = np.asarray(self.keep)
    if keep.dtype != bool or keep.size != p:
      raise ValueError(
        f"{self.modality} slot {self.slot}: keep must be a bool mask of {p} patches, got {keep.dtype} {keep.shape}"
      )
    return order[keep.ravel()[order]]

  def flat_codes(self, vocab: Vocabulary) -> np.ndarray:
    spec = vocab.specs[self.modality]
    c = np.asarray(self.codes)
    if not np.issubdtype(c.dtype, np.integer):
      raise ValueError(f"{self.modality} slot {self.slot}: codes must be integers, got {c.dtype}")
    if c.shape not in ((vocab.grid, vocab.grid, spec.n_codes), (vocab.num_patches, spec.n_codes)):
      raise ValueError(
        f"{self.modality} slot {self.slot}: codes must be ({vocab.grid}, {vocab.grid}, "
        f"{spec.n_codes}) or ({vocab.num_patches}, {spec.n_codes}), got {c.shape}"
      )
    return c.reshape(vocab.num_patches, spec.n_codes)


def _flatten(vocab: Vocabulary, segments: Sequence[Segment], need_codes: bool):
  mods, slots, patches, codes, sup = [], [], [], [], []
  for seg in segments:
    vocab._check(seg.modality, slot=seg.slot)
    idx = seg.patches(vocab)
    k = idx.shape[0]
    mods.append(np.full(k, vocab.modality_index[seg.modality]))
    slots.append(np.full(k, seg.slot))
    patches.append(idx)
    block = np.zeros((k, vocab.max_codes), np.int64)
    if seg.codes is not None:
      block[:, : vocab.specs[seg.modality].n_codes] = seg.flat_codes(vocab)[idx]
    elif need_codes:
      raise ValueError(f"{seg.modality} slot {seg.slot}: evidence segments need codes")
    codes.append(block)
    s = seg.slot >= vocab.unsupervised_slots if seg.supervised is None else bool(seg.supervised)
    sup.append(np.full(k, s))
  if not segments:
    e = np.zeros(0, np.int64)
    return e, e, e, np.zeros((0, vocab.max_codes), np.int64), np.zeros(0, bool)
  return (
    np.concatenate(mods),
    np.concatenate(slots),
    np.concatenate(patches),
    np.concatenate(codes),
    np.concatenate(sup),
  )


def serialize(vocab: Vocabulary, segments: Sequence[Segment]) -> TokenSequence:
  """Segments in sequence order -> one TokenSequence (tokens, positions, modality, loss weights)."""
  return serialize_blocks(vocab, *_flatten(vocab, segments, need_codes=True))


@dataclasses.dataclass
class ParsedSequence:
  """What a sequence says: per (modality, slot), a code grid and which patches are present."""

  codes: dict[tuple[str, int], np.ndarray]  # (Hp, Wp, n_codes) int32, -1 where absent
  present: dict[tuple[str, int], np.ndarray]  # (Hp, Wp) bool
  order: dict[tuple[str, int], np.ndarray]  # patch indices in the order they appeared


def parse(vocab: Vocabulary, tokens: np.ndarray, *, allow_partial: bool = False) -> ParsedSequence:
  """Tokens (L,) -> per-modality code grids. PAD tokens are skipped.

  The sequence must be whole blocks: a pointer followed by exactly its modality's n_codes
  value ids, each in its code position's range. A patch that appears twice keeps its last
  value (counterfactual overwrites). allow_partial: accept a trailing incomplete block (a
  sequence being decoded) and ignore it.
  """
  tokens = np.asarray(tokens)
  if tokens.ndim != 1 or not np.issubdtype(tokens.dtype, np.integer):
    raise ValueError(f"parse: tokens must be a 1-D integer array, got {tokens.dtype} {tokens.shape}")
  tokens = tokens[tokens != PAD_ID].astype(np.int64)
  if tokens.size and (tokens.min() < 0 or tokens.max() >= vocab.num_used_ids):
    bad = int(tokens[(tokens < 0) | (tokens >= vocab.num_used_ids)][0])
    raise ValueError(f"parse: token id {bad} is outside the vocabulary [0, {vocab.num_used_ids})")
  ttype = vocab.np_type_of_id[tokens]
  is_ptr = ttype % 2 == 1
  starts = np.flatnonzero(is_ptr)
  if tokens.size and (starts.size == 0 or starts[0] != 0):
    raise ValueError("parse: a sequence must start with a pointer token")
  m_idx = vocab.np_modality_of_id[tokens[starts]]
  want = 1 + vocab.np_n_codes[m_idx]
  got = np.diff(np.append(starts, tokens.size))
  short = np.flatnonzero(got != want)
  if short.size:
    last_partial = allow_partial and short.size == 1 and short[0] == starts.size - 1 and got[-1] < want[-1]
    if not last_partial:
      i = int(short[0])
      raise ValueError(
        f"parse: block at token {starts[i]} ({vocab.modalities[m_idx[i]]} pointer) has "
        f"{got[i] - 1} values, expected {want[i] - 1}"
      )
    starts, m_idx, want = starts[:-1], m_idx[:-1], want[:-1]
  out_codes, out_present, out_order = {}, {}, {}
  ptr_ids = tokens[starts]
  for mi, m in enumerate(vocab.modalities):
    sel = m_idx == mi
    if not sel.any():
      continue
    n = vocab.specs[m].n_codes
    rel = ptr_ids[sel] - vocab.np_pointer_base[mi]
    slots = rel // vocab.num_patches + vocab.first_slot(m)
    patches = rel % vocab.num_patches
    val_pos = starts[sel][:, None] + 1 + np.arange(n)[None, :]
    vals = tokens[val_pos]
    lo = vocab.np_value_base[mi, :n][None, :]
    ok = (vals >= lo) & (vals < lo + vocab.specs[m].codebook_size)
    if not ok.all():
      r, j = np.argwhere(~ok)[0]
      raise ValueError(
        f"parse: value id {vals[r, j]} at token {val_pos[r, j]} is not a {m} code-{j} value "
        f"(range [{lo[0, j]}, {lo[0, j] + vocab.specs[m].codebook_size}))"
      )
    for s in np.unique(slots):
      ss = slots == s
      grid = np.full((vocab.num_patches, n), -1, np.int32)
      grid[patches[ss]] = (vals[ss] - lo).astype(np.int32)  # later duplicates win
      present = np.zeros(vocab.num_patches, bool)
      present[patches[ss]] = True
      key = (m, int(s))
      out_codes[key] = grid.reshape(vocab.grid, vocab.grid, n)
      out_present[key] = present.reshape(vocab.grid, vocab.grid)
      out_order[key] = patches[ss].astype(np.int32)
  return ParsedSequence(out_codes, out_present, out_order)
