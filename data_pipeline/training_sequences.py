"""One training example = f(seed, epoch, index): plan (random choices), store read, serialise.

`SequenceBuilder` is the picklable callable the grain pipeline maps over (epoch-shuffled)
clip positions. Its randomness comes only from (seed, epoch, index-in-epoch), never from
worker or host identity, so a global example is the same whatever reads it.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.sequence_recipe import Plan, SequenceRecipe
from data_pipeline.token_store import TokenStore, flow_array, render_array
from p3sim_jax.sequence.serialize import serialize_blocks


def example_rng(seed: int, epoch: int, index_in_epoch: int) -> np.random.Generator:
  """A counter-based stream keyed by (seed, epoch, index): distinct keys, independent streams."""
  seed, epoch, index = int(seed), int(epoch), int(index_in_epoch)
  if not (0 <= seed < 1 << 64 and 0 <= epoch < 1 << 24 and 0 <= index < 1 << 40):
    raise ValueError(f"example key out of range: seed {seed}, epoch {epoch}, index {index}")
  return np.random.Generator(np.random.Philox(key=(seed << 64) | (epoch << 40) | index))


def check_store_for_recipe(store: TokenStore, recipe: SequenceRecipe) -> None:
  """ValueError unless the store can feed the recipe: the same vocabulary, the rendered RGB its
  evidence modes take, flow codes of its flow reference. Called by SequenceBuilder and, before
  a run writes anything, by data_pipeline.psi_data."""
  store.check_compatible(recipe.vocab)
  wants = [m.name for m in recipe.modes.values() if m.rgb_evidence is not None and m.prob > 0]
  if recipe.rgb_evidence and wants and not (len(store) and store.render_gaps.max() > 0):
    raise ValueError(
      f"data.rgb_evidence is on and modes {wants} take rendered target-RGB evidence, but the token store "
      f"{store.path} holds no rgb_render arrays: rebuild it with experiments.preprocess and "
      f"--config.data.rgb_evidence=True (or train with --config.data.rgb_evidence=False)"
    )
  if "flow" in store.modalities and store.flow_reference != recipe.flow_reference:
    raise ValueError(
      f"the token store {store.path} holds flow relative to {store.flow_reference!r}, but data.flow_reference is "
      f"{recipe.flow_reference!r}: rebuild the store with experiments.preprocess under this config, or train "
      f"with --config.data.flow_reference={store.flow_reference}"
    )


class SequenceBuilder:
  def __init__(self, store: TokenStore, recipe: SequenceRecipe, seed: int, *, with_index: bool = False):
    check_store_for_recipe(store, recipe)
    self.store, self.recipe, self.seed, self.with_index = store, recipe, int(seed), with_index
    self.vocab = recipe.vocab
    # Per clip: which modalities it has, as a bitmask (3M clips must not cost 3M dicts).
    mods = list(store.modalities)
    self._mask = np.zeros(len(store), np.int64)
    for b, m in enumerate(mods):
      self._mask |= store.has[m].astype(np.int64) << b
    self._has_of_mask = {int(k): {m: bool(k >> b & 1) for b, m in enumerate(mods)} for k in np.unique(self._mask)}
    key = store.frames * (1 << len(mods)) + self._mask
    uniq, inverse = np.unique(key, return_inverse=True)
    ok = np.array(
      [recipe.usable(int(k >> len(mods)), self._has_of_mask[int(k & ((1 << len(mods)) - 1))]).any() for k in uniq], bool
    )
    self.usable_clips = np.flatnonzero(ok[inverse.ravel()]) if len(store) else np.zeros(0, np.int64)

  def plan(self, epoch: int, index_in_epoch: int, clip: int) -> Plan:
    rng = example_rng(self.seed, epoch, index_in_epoch)
    return self.recipe.plan(
      rng, int(self.store.frames[clip]), self._has_of_mask[int(self._mask[clip])], int(self.store.flow_gaps[clip])
    )

  def rgb_evidence_pair(self, plan: Plan, clip: int) -> tuple[int, int, int] | None:
    """(source slot, target slot, gap) of the plan's rendered target-RGB evidence, or None
    (the recipe's rgb_evidence is off, the mode has none, or the store has no render for the gap)."""
    mode = self.recipe.modes.get(plan.mode)
    if not self.recipe.rgb_evidence or mode is None or mode.rgb_evidence is None:
      return None
    src, tgt = mode.rgb_evidence
    if tgt >= len(plan.frames):
      return None
    gap = int(plan.frames[tgt]) - int(plan.frames[src])
    if not 1 <= gap <= int(self.store.render_gaps[clip]):
      return None
    return src, tgt, gap

  def build(self, plan: Plan, clip: int) -> dict[str, np.ndarray]:
    v = self.vocab
    segments = self.segments(plan, clip)
    n = int(plan.counts.sum())
    modality = np.empty(n, np.int64)
    slot = np.empty(n, np.int64)
    patch = np.empty(n, np.int64)
    codes = np.zeros((n, v.max_codes), np.int64)
    sup = np.empty(n, bool)
    o = 0
    for m, t, idx, c, supervised in segments:
      k = len(idx)
      modality[o : o + k] = v.modality_index[m]
      slot[o : o + k] = t
      patch[o : o + k] = idx
      codes[o : o + k, : c.shape[1]] = c
      sup[o : o + k] = supervised
      o += k
    seq = serialize_blocks(v, modality, slot, patch, codes, sup, check=False)
    out = {"tokens": seq.tokens, "positions": seq.positions, "modality": seq.modality, "loss_weights": seq.loss_weights}
    return out

  def segments(self, plan: Plan, clip: int) -> list[tuple]:
    """The plan's segments in sequence order, each (modality, slot, patch indices (k,), codes
    (k, n_codes), supervised), with the rendered target-RGB evidence split off where the plan
    takes it (with_rgb_evidence); `build` serialises them."""
    v = self.vocab
    # One store read per array (modality, or flow over one gap), covering every frame it needs.
    need: dict[str, list[int]] = {}
    for (m, t), k in zip(plan.segments, plan.counts):
      if k:
        a, f = _array_and_frame(plan, m, t)
        need.setdefault(a, [])
        if f not in need[a]:
          need[a].append(f)
    evidence = self.rgb_evidence_pair(plan, clip)
    if evidence is not None:
      src, _, gap = evidence
      need[render_array(gap)] = [int(plan.frames[src])]
    names = list(need)
    grids = dict(zip(names, self.store.read([(a, clip, need[a]) for a in names])))

    # Segments as (modality, slot, patch indices, codes (k, n), supervised), in sequence order.
    segments = []
    for (m, t), k, idx in zip(plan.segments, plan.counts, plan.patches):
      if not k:
        continue
      a, f = _array_and_frame(plan, m, t)
      g = grids[a][need[a].index(f)].reshape(v.num_patches, -1)
      segments.append((m, t, idx, g[idx], t >= v.unsupervised_slots))
    if evidence is not None:
      render = grids[render_array(evidence[2])][0].reshape(v.num_patches, -1)
      segments = with_rgb_evidence(segments, evidence[1], render)
    return segments

  def __call__(self, global_index: int, clip_position: int) -> dict[str, np.ndarray]:
    """grain map_with_index: global index (epoch * N + i) and the epoch-shuffled clip position."""
    n = len(self.usable_clips)
    epoch, i = divmod(int(global_index), n)
    clip = int(self.usable_clips[int(clip_position)])
    out = self.build(self.plan(epoch, i, clip), clip)
    if self.with_index:
      out["example_index"] = np.int32(global_index % (1 << 31))
    return out


def with_rgb_evidence(segments: list, target: int, render: np.ndarray) -> list:
  """Split the target slot's RGB segment by Gamma's render (P, n_rgb + 1: codes, valid):
  its patches that the render covers reliably become an unsupervised evidence segment with
  the rendered codes, placed before the target slot's depth and RGB (after its flow), as the
  simulator's prompt has it (rgb_sparse, then depth, then the RGB queries); the others stay
  supervised targets with their true codes, in their order. The token count is unchanged."""
  out, where, rendered = [], None, None
  for seg in segments:
    m, t, idx, codes, supervised = seg
    if where is None and t == target and m != "flow":
      where = len(out)
    if m == "rgb" and t == target:
      valid = render[idx, -1] == 1
      rendered = ("rgb", t, idx[valid], render[idx[valid], :-1], False)
      seg = ("rgb", t, idx[~valid], codes[~valid], supervised)
    out.append(seg)
  if rendered is None or not len(rendered[2]):
    return segments
  out.insert(where, rendered)
  return [s for s in out if len(s[2])]


def _array_and_frame(plan: Plan, modality: str, slot: int) -> tuple[str, int]:
  """The store array and clip frame of segment (modality, slot): flow into slot t is the
  flow from frame[t-1] over frame[t] - frame[t-1] frames, stored at frame[t-1]."""
  if modality != "flow":
    return modality, int(plan.frames[slot])
  f0, f1 = int(plan.frames[slot - 1]), int(plan.frames[slot])
  return flow_array(f1 - f0), f0
