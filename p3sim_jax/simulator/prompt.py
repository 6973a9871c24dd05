"""One simulation step as a pointer-value prompt (the paper's flexible inference pathways).

Evidence, in this order (each segment's patches in a random order):
  [I_anchor  rgb, slot 0, every patch]            (multi-step rollouts: the first frame)
  I_src      rgb, context slot, every patch
  D_src      depth, context slot, every patch
  F_src->tgt flow into the target slot, only the patches Gamma marks valid
  [I_tgt^sp  rgb, target slot, the patches Gamma renders reliably] (rgb_evidence="geometry")
  D_tgt^sp   depth, target slot, only the patches Gamma marks valid
Queries (pointers the sampler writes, values it draws):
  D_tgt      depth, target slot, the patches D_tgt^sp lacks     D_1 ~ Psi(I_0, D_0, F, D_1^sparse)
  I_tgt      rgb, target slot, every patch I_tgt^sp lacks       I_1 ~ Psi(I_0, D_0, F, D_1)
Because decoding is autoregressive, every RGB value is drawn after (and conditioned on)
the whole target depth. The layout follows the training sequences: flow sits between the
frames it connects and a frame's depth precedes its RGB (data_pipeline.training_sequences);
the rendered RGB evidence sits where those sequences put it, after the flow and before the
target depth (data_pipeline.training_sequences.with_rgb_evidence).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from p3sim_jax.sequence import Prompt, Segment, Vocabulary, build_prompt


@dataclasses.dataclass(frozen=True)
class SlotLayout:
  """Which frame slot holds what in one step's prompt."""

  context: int  # slot of the latest (source) frame; the flow starts here
  target: int  # slot being predicted (= context + 1)
  anchor: int | None = None  # slot of the first frame's RGB in multi-step rollouts

  @classmethod
  def for_step(cls, vocab: Vocabulary, with_anchor: bool) -> SlotLayout:
    if with_anchor:
      if vocab.max_frames < 3:
        raise ValueError(f"an anchor frame needs max_frames >= 3 (the vocabulary has {vocab.max_frames})")
      return cls(context=1, target=2, anchor=0)
    if vocab.max_frames < 2:
      raise ValueError(f"a step needs max_frames >= 2 (the vocabulary has {vocab.max_frames})")
    return cls(context=0, target=1)


@dataclasses.dataclass
class StepPrompt:
  prompt: Prompt
  layout: SlotLayout
  depth_evidence: np.ndarray  # (G, G) bool: target-depth patches given as evidence
  flow_evidence: np.ndarray  # (G, G) bool: flow patches given as evidence
  depth_query: np.ndarray  # (G, G) bool: target-depth patches Psi samples
  rgb_query: np.ndarray  # (G, G) bool: target-RGB patches Psi samples
  counts: dict  # patches per segment name (see `segments`)
  segments: list  # [(name, modality, slot, n_patches, "evidence" | "query")] in order
  rgb_evidence: np.ndarray | None = None  # (G, G) bool: target-RGB patches given (Gamma's render)


def step_prompt(
  vocab: Vocabulary,
  rng: np.random.Generator,
  layout: SlotLayout,
  *,
  rgb_context: np.ndarray,
  depth_context: np.ndarray,
  depth_sparse: np.ndarray | None,
  depth_valid: np.ndarray,
  flow: np.ndarray | None,
  flow_valid: np.ndarray,
  rgb_anchor: np.ndarray | None = None,
  sample_depth: bool = True,
  rgb_sparse: np.ndarray | None = None,
  rgb_valid: np.ndarray | None = None,
) -> StepPrompt:
  """Code grids (G, G, n_codes) int and patch masks (G, G) bool -> the step's prompt.

  depth_sparse / flow / rgb_sparse None: that evidence is left out (its mask is ignored).
  rgb_sparse: the RGB codes of Gamma's render of the source into the target, given on the
  rgb_valid patches; the RGB queries are the other patches (evidence and queries partition
  the grid).
  """
  g, p = vocab.grid, vocab.num_patches
  if rgb_sparse is not None and rgb_valid is None:
    raise ValueError("rgb_sparse needs its rgb_valid patch mask")
  masks = [("depth_valid", depth_valid), ("flow_valid", flow_valid)]
  if rgb_sparse is not None:
    masks.append(("rgb_valid", rgb_valid))
  for name, mask in masks:
    if np.asarray(mask).shape != (g, g) or np.asarray(mask).dtype != bool:
      raise ValueError(
        f"{name} must be a ({g}, {g}) bool patch mask, got {np.asarray(mask).dtype} {np.asarray(mask).shape}"
      )
  if (rgb_anchor is None) != (layout.anchor is None):
    raise ValueError("rgb_anchor must be given exactly when the layout has an anchor slot")
  depth_ev = np.asarray(depth_valid, bool) if depth_sparse is not None else np.zeros((g, g), bool)
  flow_ev = np.asarray(flow_valid, bool) if flow is not None else np.zeros((g, g), bool)
  rgb_ev = np.asarray(rgb_valid, bool) if rgb_sparse is not None else np.zeros((g, g), bool)
  depth_q = ~depth_ev if sample_depth else np.zeros((g, g), bool)
  rgb_q = ~rgb_ev
  perm = lambda: rng.permutation(p)

  evidence, queries, segments = [], [], []

  def add(name, seg, kind):
    n = int(seg.keep.sum()) if seg.keep is not None else p
    if n == 0:
      return
    segments.append((name, seg.modality, seg.slot, n, kind))
    (evidence if kind == "evidence" else queries).append(seg)

  if layout.anchor is not None:
    add("rgb_anchor", Segment("rgb", layout.anchor, rgb_anchor, order=perm()), "evidence")
  add("rgb_context", Segment("rgb", layout.context, rgb_context, order=perm()), "evidence")
  add("depth_context", Segment("depth", layout.context, depth_context, order=perm()), "evidence")
  if flow is not None:
    add("flow", Segment("flow", layout.target, flow, order=perm(), keep=flow_ev), "evidence")
  if rgb_sparse is not None:
    add("rgb_sparse", Segment("rgb", layout.target, rgb_sparse, order=perm(), keep=rgb_ev), "evidence")
  if depth_sparse is not None:
    add("depth_sparse", Segment("depth", layout.target, depth_sparse, order=perm(), keep=depth_ev), "evidence")
  add("depth_query", Segment("depth", layout.target, order=perm(), keep=depth_q), "query")
  add("rgb_query", Segment("rgb", layout.target, order=perm(), keep=rgb_q), "query")
  prompt = build_prompt(vocab, evidence, queries)
  counts = {
    name: 0
    for name in (
      "rgb_anchor",
      "rgb_context",
      "depth_context",
      "flow",
      "rgb_sparse",
      "depth_sparse",
      "depth_query",
      "rgb_query",
    )
  }
  counts.update({name: n for name, _, _, n, _ in segments})
  return StepPrompt(prompt, layout, depth_ev, flow_ev, depth_q, rgb_q, counts, segments, rgb_ev)
