"""One training example = f(seed, epoch, index): plan (random choices), store read, serialise.

`SequenceBuilder` is the picklable callable the grain pipeline maps over (epoch-shuffled)
clip positions. Its randomness comes only from (seed, epoch, index-in-epoch), never from
worker or host identity, so a global example is the same whatever reads it.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.sequence_recipe import Plan, SequenceRecipe
from data_pipeline.token_store import TokenStore, flow_array
from p3sim_jax.sequence.serialize import serialize_blocks


def example_rng(seed: int, epoch: int, index_in_epoch: int) -> np.random.Generator:
  """A counter-based stream keyed by (seed, epoch, index): distinct keys, independent streams."""
  seed, epoch, index = int(seed), int(epoch), int(index_in_epoch)
  if not (0 <= seed < 1 << 64 and 0 <= epoch < 1 << 24 and 0 <= index < 1 << 40):
    raise ValueError(f"example key out of range: seed {seed}, epoch {epoch}, index {index}")
  return np.random.Generator(np.random.Philox(key=(seed << 64) | (epoch << 40) | index))


class SequenceBuilder:
  def __init__(self, store: TokenStore, recipe: SequenceRecipe, seed: int, *, with_index: bool = False):
    store.check_compatible(recipe.vocab)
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

  def build(self, plan: Plan, clip: int) -> dict[str, np.ndarray]:
    v = self.vocab
    # One store read per array (modality, or flow over one gap), covering every frame it needs.
    need: dict[str, list[int]] = {}
    for (m, t), k in zip(plan.segments, plan.counts):
      if k:
        a, f = _array_and_frame(plan, m, t)
        need.setdefault(a, [])
        if f not in need[a]:
          need[a].append(f)
    names = list(need)
    grids = dict(zip(names, self.store.read([(a, clip, need[a]) for a in names])))

    n = int(plan.counts.sum())
    modality = np.empty(n, np.int64)
    slot = np.empty(n, np.int64)
    patch = np.concatenate(plan.patches) if n else np.zeros(0, np.int64)
    codes = np.zeros((n, v.max_codes), np.int64)
    sup = np.empty(n, bool)
    o = 0
    for (m, t), k, idx in zip(plan.segments, plan.counts, plan.patches):
      if not k:
        continue
      a, f = _array_and_frame(plan, m, t)
      g = grids[a][need[a].index(f)].reshape(v.num_patches, -1)
      modality[o : o + k] = v.modality_index[m]
      slot[o : o + k] = t
      codes[o : o + k, : g.shape[1]] = g[idx]
      sup[o : o + k] = t >= v.unsupervised_slots
      o += k
    seq = serialize_blocks(v, modality, slot, patch, codes, sup, check=False)
    out = {"tokens": seq.tokens, "positions": seq.positions, "modality": seq.modality, "loss_weights": seq.loss_weights}
    return out

  def __call__(self, global_index: int, clip_position: int) -> dict[str, np.ndarray]:
    """grain map_with_index: global index (epoch * N + i) and the epoch-shuffled clip position."""
    n = len(self.usable_clips)
    epoch, i = divmod(int(global_index), n)
    clip = int(self.usable_clips[int(clip_position)])
    out = self.build(self.plan(epoch, i, clip), clip)
    if self.with_index:
      out["example_index"] = np.int32(global_index % (1 << 31))
    return out


def _array_and_frame(plan: Plan, modality: str, slot: int) -> tuple[str, int]:
  """The store array and clip frame of segment (modality, slot): flow into slot t is the
  flow from frame[t-1] over frame[t] - frame[t-1] frames, stored at frame[t-1]."""
  if modality != "flow":
    return modality, int(plan.frames[slot])
  f0, f1 = int(plan.frames[slot - 1]), int(plan.frames[slot])
  return flow_array(f1 - f0), f0
