"""The vocabulary of Psi: pointer ids, value ids, token types and (x, y, t, c) positions.

A scene variable is one patch of one modality in one frame slot. In a sequence it is a
*block*: one pointer token that names the variable, then the variable's value tokens
(its HLQ codes: RGB 4, depth 2, flow 2 by default). The id table, in order:

| ids                                   | meaning                                             |
|---------------------------------------|-----------------------------------------------------|
| 0                                     | PAD (never in training sequences; prompt batching)  |
| pointer block of rgb                  | rgb pointer of (slot s, patch p): base + s*P + p,   |
|                                       | slots 0..max_frames-1                               |
| pointer block of depth                | same layout, slots 0..max_frames-1                  |
| pointer block of flow                 | flow *into* slot s (from slot s-1), s = 1..F-1:     |
|                                       | base + (s-1)*P + p                                  |
| value block of rgb                    | per_modality: one range of codebook_size ids shared |
|                                       | by the modality's code positions; per_code: one     |
|                                       | range per code position                             |
| value blocks of depth, flow           | same                                                |
| unused tail                           | pads vocab_size up to a multiple of vocab_multiple  |

P = (image_size / patch_size)^2 patches per frame, patch p = row * Wp + col (raster).

Positions (x, y, t, c) of every token: x = patch column in [0, Wp), y = patch row in
[0, Hp), t = frame slot in [0, max_frames) (flow: the slot it flows into), c = channel
group in [0, num_channels): per modality one group for its pointer and one per code
position (rgb 0..4, depth 5..7, flow 8..10 with the default code counts).

Token types (the model's learned modality embedding, per-type losses): 0 pad, then per
modality `<m>_pointer`, `<m>_value` (rgb 1, 2; depth 3, 4; flow 5, 6).

NumPy only: the loader's worker processes import this without jax.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

MODALITIES = ("rgb", "depth", "flow")
PAD_ID = 0
PAD_TYPE = 0
VALUE_ID_LAYOUTS = ("per_modality", "per_code")


@dataclasses.dataclass(frozen=True)
class ModalitySpec:
  name: str
  n_codes: int
  codebook_size: int


class Vocabulary:
  """Id arithmetic of the pointer-value language; see the module docstring for the table."""

  def __init__(
    self,
    *,
    image_size: int,
    patch_size: int,
    max_frames: int,
    modalities: Mapping[str, tuple[int, int]],
    value_ids: str = "per_modality",
    vocab_multiple: int = 1,
    unsupervised_slots: int = 1,
  ):
    if image_size <= 0 or patch_size <= 0 or image_size % patch_size:
      raise ValueError(f"image_size {image_size} must be a positive multiple of patch_size {patch_size}")
    if max_frames < 1:
      raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    if value_ids not in VALUE_ID_LAYOUTS:
      raise ValueError(f"value_ids must be one of {VALUE_ID_LAYOUTS}, got {value_ids!r}")
    unknown = set(modalities) - set(MODALITIES)
    if unknown:
      raise ValueError(f"unknown modalities {sorted(unknown)}; known: {MODALITIES}")
    if "rgb" not in modalities:
      raise ValueError("the vocabulary needs rgb")
    self.image_size, self.patch_size, self.max_frames = image_size, patch_size, max_frames
    self.grid = image_size // patch_size  # Hp == Wp
    self.num_patches = self.grid * self.grid
    self.value_ids = value_ids
    self.unsupervised_slots = int(unsupervised_slots)
    self.specs: dict[str, ModalitySpec] = {}
    for name in MODALITIES:  # fixed order: ids are stable
      if name not in modalities:
        continue
      n_codes, codebook_size = (int(v) for v in modalities[name])
      if n_codes < 1 or codebook_size < 2:
        raise ValueError(f"{name}: n_codes {n_codes} and codebook_size {codebook_size} must be >= 1 and >= 2")
      self.specs[name] = ModalitySpec(name, n_codes, codebook_size)
    self.modalities = tuple(self.specs)
    self.modality_index = {m: i for i, m in enumerate(self.modalities)}
    self.max_codes = max(s.n_codes for s in self.specs.values())

    next_id = PAD_ID + 1
    self._pointer_base: dict[str, int] = {}
    for m in self.modalities:
      self._pointer_base[m] = next_id
      next_id += self.num_slots(m) * self.num_patches
    self.pointer_range = (PAD_ID + 1, next_id)
    self._value_base: dict[str, list[int]] = {}
    for m in self.modalities:
      spec = self.specs[m]
      if value_ids == "per_modality":
        self._value_base[m] = [next_id] * spec.n_codes
        next_id += spec.codebook_size
      else:
        self._value_base[m] = [next_id + j * spec.codebook_size for j in range(spec.n_codes)]
        next_id += spec.n_codes * spec.codebook_size
    self.num_used_ids = next_id
    mult = max(1, int(vocab_multiple))
    self.vocab_size = -(-next_id // mult) * mult

    self._channel_base: dict[str, int] = {}
    c = 0
    for m in self.modalities:
      self._channel_base[m] = c
      c += 1 + self.specs[m].n_codes
    self.num_channels = c
    self.token_type_names = ("pad",) + tuple(f"{m}_{k}" for m in self.modalities for k in ("pointer", "value"))
    self.num_token_types = len(self.token_type_names)
    self._build_tables()

  # -- construction from the config section ----------------------------------------------
  @classmethod
  def from_config(cls, seq_cfg: Any) -> Vocabulary:
    """From the `sequence` section of a config (experiments/configs/common_sequence.py)."""
    c = seq_cfg  # a ConfigDict or a plain nested dict: item access works for both
    mods = {
      m: (c["modalities"][m]["n_codes"], c["modalities"][m]["codebook_size"])
      for m in MODALITIES
      if m in c["modalities"]
    }
    return cls(
      image_size=c["image_size"],
      patch_size=c["patch_size"],
      max_frames=c["max_frames"],
      modalities=mods,
      value_ids=c["value_ids"],
      vocab_multiple=c["vocab_multiple"],
      unsupervised_slots=c["unsupervised_slots"],
    )

  # -- per-modality facts ----------------------------------------------------------------
  def num_slots(self, modality: str) -> int:
    """Frame slots a modality can occupy (flow connects consecutive slots: one fewer)."""
    return self.max_frames - 1 if modality == "flow" else self.max_frames

  def first_slot(self, modality: str) -> int:
    return 1 if modality == "flow" else 0

  def tokens_per_patch(self, modality: str) -> int:
    return 1 + self.specs[modality].n_codes

  def pointer_type(self, modality: str) -> int:
    return 1 + 2 * self.modality_index[modality]

  def value_type(self, modality: str) -> int:
    return 2 + 2 * self.modality_index[modality]

  def channel(self, modality: str, code: int | None) -> int:
    """Channel group c: the modality's pointer (code=None) or its value at code position `code`."""
    return self._channel_base[modality] + (0 if code is None else 1 + code)

  def _check(self, modality: str, slot: int | None = None, code: int | None = None):
    if modality not in self.specs:
      raise ValueError(f"modality {modality!r} not in this vocabulary {self.modalities}")
    if slot is not None:
      lo = self.first_slot(modality)
      if not lo <= slot < self.max_frames:
        raise ValueError(f"{modality} slot {slot} outside [{lo}, {self.max_frames})")
    if code is not None and not 0 <= code < self.specs[modality].n_codes:
      raise ValueError(f"{modality} has {self.specs[modality].n_codes} codes; got code index {code}")

  def pointer_id(self, modality: str, slot, patch):
    """Pointer id(s) of (modality, frame slot, patch index); vectorised over slot/patch."""
    self._check(modality)
    slot, patch = np.asarray(slot), np.asarray(patch)
    lo = self.first_slot(modality)
    if np.any((slot < lo) | (slot >= self.max_frames)) or np.any((patch < 0) | (patch >= self.num_patches)):
      raise ValueError(
        f"{modality} pointer out of range: slots in [{lo}, {self.max_frames}), patches in [0, {self.num_patches})"
      )
    return self._pointer_base[modality] + (slot - lo) * self.num_patches + patch

  def value_range(self, modality: str, code: int = 0) -> tuple[int, int]:
    """[lo, hi) of the ids a value at code position `code` may take: the sampler's mask."""
    self._check(modality, code=code)
    lo = self._value_base[modality][code]
    return lo, lo + self.specs[modality].codebook_size

  def value_id(self, modality: str, code: int, value):
    lo, hi = self.value_range(modality, code)
    value = np.asarray(value)
    if np.any((value < 0) | (value >= hi - lo)):
      raise ValueError(f"{modality} code {code}: values must lie in [0, {hi - lo})")
    return lo + value

  @property
  def position_ranges(self) -> dict[str, int]:
    """Exclusive upper bound of each position axis (the rotary tables' sizes)."""
    return {"x": self.grid, "y": self.grid, "t": self.max_frames, "c": self.num_channels}

  # -- vectorised tables for serialize / parse --------------------------------------------
  def _build_tables(self):
    n = len(self.modalities)
    self.np_n_codes = np.array([self.specs[m].n_codes for m in self.modalities], np.int64)
    self.np_pointer_base = np.array([self._pointer_base[m] for m in self.modalities], np.int64)
    self.np_first_slot = np.array([self.first_slot(m) for m in self.modalities], np.int64)
    self.np_codebook = np.array([self.specs[m].codebook_size for m in self.modalities], np.int64)
    # value_base[m, j]: base id of code position j (entries beyond n_codes are unused).
    self.np_value_base = np.zeros((n, self.max_codes), np.int64)
    for i, m in enumerate(self.modalities):
      self.np_value_base[i, : self.specs[m].n_codes] = self._value_base[m]
    self.np_channel_base = np.array([self._channel_base[m] for m in self.modalities], np.int64)
    # Per id: token type, modality index, and for values the code position (-1: any, per_modality).
    self.np_type_of_id = np.zeros(self.vocab_size, np.int32)
    self.np_modality_of_id = np.full(self.vocab_size, -1, np.int32)
    self.np_code_of_id = np.full(self.vocab_size, -1, np.int32)
    for i, m in enumerate(self.modalities):
      b = self._pointer_base[m]
      e = b + self.num_slots(m) * self.num_patches
      self.np_type_of_id[b:e] = self.pointer_type(m)
      self.np_modality_of_id[b:e] = i
      for j in range(self.specs[m].n_codes):
        lo, hi = self.value_range(m, j)
        self.np_type_of_id[lo:hi] = self.value_type(m)
        self.np_modality_of_id[lo:hi] = i
        if self.value_ids == "per_code":
          self.np_code_of_id[lo:hi] = j
    # Ids past num_used_ids stay type 0 and modality -1: parse rejects them.

  def describe(self) -> str:
    """The id table of this configuration as Markdown (for docs and logs)."""
    rows = ["| ids | meaning |", "|---|---|", f"| {PAD_ID} | PAD |"]
    for m in self.modalities:
      b = self._pointer_base[m]
      lo = self.first_slot(m)
      rows.append(
        f"| {b}..{b + self.num_slots(m) * self.num_patches - 1} | {m} pointers: slot s in "
        f"[{lo}, {self.max_frames}), patch p in [0, {self.num_patches}): {b} + (s-{lo})*{self.num_patches} + p |"
      )
    for m in self.modalities:
      for j in range(self.specs[m].n_codes):
        if self.value_ids == "per_modality" and j:
          continue
        lo, hi = self.value_range(m, j)
        which = "all code positions" if self.value_ids == "per_modality" else f"code {j}"
        rows.append(f"| {lo}..{hi - 1} | {m} values ({which}) |")
    if self.vocab_size > self.num_used_ids:
      rows.append(f"| {self.num_used_ids}..{self.vocab_size - 1} | unused (padding to a multiple) |")
    rows.append(
      f"\nvocab_size={self.vocab_size}, num_token_types={self.num_token_types} "
      f"{self.token_type_names}, positions x<{self.grid} y<{self.grid} t<{self.max_frames} "
      f"c<{self.num_channels}"
    )
    return "\n".join(rows)

  def __repr__(self):
    mods = ", ".join(f"{m}:{s.n_codes}x{s.codebook_size}" for m, s in self.specs.items())
    return (
      f"Vocabulary({self.image_size}px/{self.patch_size}, {self.max_frames} slots, {mods}, "
      f"{self.value_ids}, vocab_size={self.vocab_size})"
    )
