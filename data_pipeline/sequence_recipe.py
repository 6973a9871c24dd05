"""Training-sequence recipes: modes, temporal regimes, and the per-example plan.

A *mode* picks (i) the modalities, (ii) the number of frames (2-4), and comes with hard
keep caps per (modality, first/later frame), optionally per slot (`depth_0`, `flow_1`, ...), and
may fix, per slot, whether depth precedes RGB; a *regime* picks the temporal spacing (a gap
range between consecutive chosen frames). Both are drawn with the config's probabilities
from the modes the clip supports (it has the modalities and enough frames) and that can
fill the sequence length exactly (decided once per (mode, frames) by the allocator; the
others are skipped with a warning, so one config serves 4096 and 8192).

Layout of one sequence, frame slot by slot: [flow into t] [depth t] [rgb t] [depth t]:
flow sits between the RGB frames it connects, depth goes before or after its frame's RGB
(a coin per frame). A mode may be any non-empty subset of rgb, depth, flow. Inside a segment the kept patches come in a random permutation.
A mode with flow draws its gaps from the regime too, each capped at the longest flow gap the
store holds for that clip (`max_flow_gap`: 1 for a store with adjacent flow only, where such
a mode always uses gap 1 and its regime is "adjacent"; see token_store "flow@g").
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from data_pipeline.allocator import allocate, is_feasible
from geometry.flow_reference import check_reference
from p3sim_jax.sequence.vocabulary import MODALITIES, Vocabulary

log = logging.getLogger(__name__)
KEEP_KEYS = ("rgb_first", "rgb_rest", "depth_first", "depth_rest", "flow")
SLOT_KEY = re.compile(r"(rgb|depth|flow)_[0-9]+")


@dataclasses.dataclass(frozen=True)
class Mode:
  name: str
  prob: float
  modalities: tuple[str, ...]
  frames: tuple[int, ...]
  keep: Mapping[str, tuple[float, float]]
  # Per slot: probability that its depth segment comes before its RGB (None: the recipe's
  # depth_before_rgb_prob for every slot). Lets a mode fix the simulator's exact layout.
  depth_before_rgb: tuple[float, ...] | None = None
  # (source slot, target slot): the target's RGB patches that Gamma renders reliably from the
  # source frame are given as evidence (the store's rendered codes, unsupervised, just before
  # the target slot's depth and RGB), the other patches stay supervised targets: the
  # simulator's rgb_evidence="geometry" prompt (training_sequences.SequenceBuilder). Used
  # only when the recipe's rgb_evidence is on and the store holds renders for the gap.
  rgb_evidence: tuple[int, int] | None = None


@dataclasses.dataclass(frozen=True)
class Regime:
  name: str
  prob: float
  gap: tuple[int, int]


@dataclasses.dataclass(frozen=True)
class Structure:
  """(mode, F) -> its segments in allocation order (slot-major, modality order)."""

  mode: Mode
  num_frames: int
  segments: tuple[tuple[str, int], ...]
  costs: tuple[int, ...]
  lo: tuple[int, ...]
  hi: tuple[int, ...]


@dataclasses.dataclass
class Plan:
  """Every random choice of one example; the store read and serialisation follow from it."""

  mode: str
  regime: str
  frames: np.ndarray  # (F,) clip frame index of each slot
  segments: list[tuple[str, int]]  # sequence order
  counts: np.ndarray  # kept patches per segment, sequence order
  patches: list[np.ndarray]  # kept patch indices per segment, in sequence order


def _pair(v, what) -> tuple[float, float]:
  a, b = (float(x) for x in v)
  if not 0.0 <= a <= b <= 1.0:
    raise ValueError(f"{what}: keep caps must satisfy 0 <= lo <= hi <= 1, got {(a, b)}")
  return a, b


def _modalities(v) -> tuple[str, ...]:
  mods = tuple(m.strip() for m in (v.split(",") if isinstance(v, str) else v) if m.strip())
  bad = [m for m in mods if m not in MODALITIES]
  if bad or not mods:
    raise ValueError(f"mode modalities {mods}: a non-empty subset of {MODALITIES}")
  return tuple(m for m in MODALITIES if m in mods)


class SequenceRecipe:
  """Parsed and validated `data.modes` / `data.regimes` for one sequence length."""

  def __init__(
    self,
    vocab: Vocabulary,
    modes: list[Mode],
    regimes: list[Regime],
    length: int,
    depth_before_rgb_prob: float = 0.5,
    rgb_evidence: bool = False,
    flow_reference: str = "image",
  ):
    self.vocab, self.length = vocab, int(length)
    self.flow_reference = check_reference(flow_reference)  # what the store's flow codes must be
    self.depth_before_rgb_prob = float(depth_before_rgb_prob)
    self.rgb_evidence = bool(rgb_evidence)
    for m in modes:
      if m.rgb_evidence is not None:
        src, tgt = m.rgb_evidence
        if not (0 <= src < tgt < min(m.frames)) or "rgb" not in m.modalities:
          raise ValueError(
            f"mode {m.name}: rgb_evidence {m.rgb_evidence} must be (source, target) slots with "
            f"0 <= source < target < {min(m.frames)} frames, in a mode with rgb"
          )
        if m.keep.get(f"rgb_{tgt}", m.keep["rgb_rest"]) != (1.0, 1.0):
          raise ValueError(
            f"mode {m.name}: rgb_evidence needs every RGB patch of slot {tgt} kept (keep.rgb_{tgt}=(1, 1))"
          )
    self.modes = {m.name: m for m in modes}
    self.regimes = [r for r in regimes if r.prob > 0]
    if not self.regimes:
      raise ValueError("data.regimes: at least one regime needs prob > 0")
    for r in self.regimes:
      if not 1 <= r.gap[0] <= r.gap[1]:
        raise ValueError(f"regime {r.name}: gap range {r.gap} must satisfy 1 <= min <= max")
    self.structures: list[tuple[Structure, float]] = []
    dropped = []
    for m in modes:
      if m.prob <= 0:
        continue
      ok = []
      for f in m.frames:
        if not 2 <= f <= vocab.max_frames:
          raise ValueError(f"mode {m.name}: {f} frames outside [2, max_frames={vocab.max_frames}]")
        for mod in m.modalities:
          if mod not in vocab.specs:
            raise ValueError(f"mode {m.name}: modality {mod} not in the sequence vocabulary")
        s = self._structure(m, f)
        if is_feasible(s.costs, s.lo, s.hi, self.length):
          ok.append(s)
        else:
          dropped.append(f"{m.name}/{f} frames (at most {sum(c * h for c, h in zip(s.costs, s.hi))} tokens)")
      for s in ok:
        self.structures.append((s, m.prob / len(ok)))
    if not self.structures:
      raise ValueError(
        f"data.modes: no mode with prob > 0 can fill {self.length} tokens exactly under its "
        f"keep caps (tried {', '.join(dropped) or 'none'})"
      )
    if dropped:
      log.warning(
        "sequence length %d: skipping (mode/frames) that cannot fill it exactly: %s", self.length, ", ".join(dropped)
      )
    self.dropped = dropped
    self._choice_cache: dict = {}
    rp = np.array([r.prob for r in self.regimes])
    self._regime_cum = np.cumsum(rp / rp.sum())
    self.mode_probs = {}
    for s, p in self.structures:
      self.mode_probs[s.mode.name] = self.mode_probs.get(s.mode.name, 0.0) + p
    z = sum(self.mode_probs.values())
    self.mode_probs = {k: v / z for k, v in self.mode_probs.items()}

  @classmethod
  def from_config(cls, config: Any, length: int | None = None) -> SequenceRecipe:
    vocab = Vocabulary.from_config(config.sequence)
    d = config.data
    modes = []
    for name, m in d.modes.items():
      keep = {k: _pair(m.keep[k], f"mode {name} keep.{k}") for k in KEEP_KEYS}
      for k in m.keep:  # per-slot caps, e.g. depth_0 or flow_1, override the key above for that slot
        if k not in KEEP_KEYS:
          if not SLOT_KEY.fullmatch(k):
            raise ValueError(f"mode {name} keep.{k}: keys are {KEEP_KEYS} or <modality>_<slot> (e.g. flow_1)")
          keep[k] = _pair(m.keep[k], f"mode {name} keep.{k}")
      order = m.get("depth_before_rgb", None)
      if order is not None:
        order = tuple(float(x) for x in order)
        if len(order) < max(int(f) for f in m.frames) or not all(0.0 <= x <= 1.0 for x in order):
          raise ValueError(f"mode {name} depth_before_rgb: one probability in [0, 1] per slot, got {order}")
      evidence = m.get("rgb_evidence", None)
      evidence = None if evidence is None else (int(evidence[0]), int(evidence[1]))
      modes.append(
        Mode(name, float(m.prob), _modalities(m.modalities), tuple(int(f) for f in m.frames), keep, order, evidence)
      )
    regimes = [Regime(name, float(r.prob), (int(r.gap[0]), int(r.gap[1]))) for name, r in d.regimes.items()]
    return cls(
      vocab,
      modes,
      regimes,
      length or config.sequence.length,
      d.depth_before_rgb_prob,
      rgb_evidence=bool(d.get("rgb_evidence", False)),
      flow_reference=str(d.get("flow_reference", "image")),
    )

  def _structure(self, m: Mode, f: int) -> Structure:
    p = self.vocab.num_patches
    segs, costs, lo, hi = [], [], [], []
    for t in range(f):
      for mod in m.modalities:
        if mod == "flow" and t == 0:
          continue
        key = "flow" if mod == "flow" else f"{mod}_{'first' if t == 0 else 'rest'}"
        a, b = m.keep.get(f"{mod}_{t}", m.keep[key])
        segs.append((mod, t))
        costs.append(self.vocab.tokens_per_patch(mod))
        lo.append(math.ceil(a * p - 1e-9))
        hi.append(math.floor(b * p + 1e-9))
    return Structure(m, f, tuple(segs), tuple(costs), tuple(lo), tuple(hi))

  # -- sampling ---------------------------------------------------------------------------
  def usable(self, frames: int, has: Mapping[str, bool]) -> np.ndarray:
    """Mask over self.structures a clip with `frames` frames and these modalities supports."""
    return np.array(
      [s.num_frames <= frames and all(has.get(m, False) for m in s.mode.modalities) for s, _ in self.structures]
    )

  def _choices(self, frames: int, has: Mapping[str, bool]):
    key = (frames, tuple(sorted(m for m, v in has.items() if v)))
    hit = self._choice_cache.get(key)
    if hit is None:
      ok = self.usable(frames, has)
      if not ok.any():
        raise ValueError(f"no mode fits a clip with {frames} frames and modalities {list(key[1])}")
      probs = np.array([p for _, p in self.structures]) * ok
      hit = self._choice_cache[key] = np.cumsum(probs / probs.sum())
    return hit

  def plan(self, rng: np.random.Generator, frames: int, has: Mapping[str, bool], max_flow_gap: int = 1) -> Plan:
    cum = self._choices(frames, has)
    s = self.structures[min(int(np.searchsorted(cum, rng.random(), side="right")), len(cum) - 1)][0]
    f = s.num_frames
    if "flow" in s.mode.modalities and max_flow_gap <= 1:
      regime, gaps = "adjacent", [1] * (f - 1)
    else:
      r = self.regimes[min(int(np.searchsorted(self._regime_cum, rng.random(), side="right")), len(self.regimes) - 1)]
      regime = r.name
      gaps = [int(g) for g in rng.integers(r.gap[0], r.gap[1] + 1, size=f - 1)]
      total = sum(gaps)
      if total > frames - 1:  # clip too short for the regime: shrink gaps
        gaps = [max(1, (g * (frames - 1)) // total) for g in gaps]
      if "flow" in s.mode.modalities:  # only gaps the store has flow for
        gaps = [min(g, int(max_flow_gap)) for g in gaps]
    start = int(rng.integers(0, frames - sum(gaps)))
    clip_frames = np.cumsum([start] + gaps)

    counts = allocate(rng, s.costs, s.lo, s.hi, self.length)
    alloc = dict(zip(s.segments, counts.tolist()))
    # Sequence order: per slot [flow into t] [depth] rgb [depth].
    p_first = self.depth_before_rgb_prob if s.mode.depth_before_rgb is None else np.asarray(s.mode.depth_before_rgb[:f])
    depth_first = (rng.random(f) < p_first).tolist()
    order = []
    for t in range(f):
      if ("flow", t) in alloc:
        order.append(("flow", t))
      if ("depth", t) in alloc and depth_first[t]:
        order.append(("depth", t))
      if ("rgb", t) in alloc:
        order.append(("rgb", t))
      if ("depth", t) in alloc and not depth_first[t]:
        order.append(("depth", t))
    order_counts = [alloc[k] for k in order]
    perms = np.argsort(rng.random((len(order), self.vocab.num_patches), dtype=np.float32), axis=1)
    patches = [perms[i, :c] for i, c in enumerate(order_counts)]
    return Plan(s.mode.name, regime, clip_frames, order, np.asarray(order_counts, np.int64), patches)
