"""How often the training recipe produces partial-dynamics prompts.

A training sequence *looks like* a partial-dynamics prompt (simulator/partial.py) when some
later frame has flow on only a few patches and very sparse depth: its flow segment keeps at
most `flow_max` of the patches and its depth segment at most `depth_max`. The recipe keeps
random patches (not whole objects), so this is the patch-count side of those prompts.

    share = partial_prompt_share(SequenceRecipe.from_config(config), samples=2000)
"""

from __future__ import annotations

import numpy as np

from data_pipeline.sequence_recipe import SequenceRecipe


def is_partial_prompt(plan, num_patches: int, flow_max: float = 0.25, depth_max: float = 0.15) -> bool:
  counts = dict(zip(plan.segments, plan.counts.tolist()))
  for (mod, t), n in counts.items():
    if mod != "flow" or n > flow_max * num_patches:
      continue
    if counts.get(("depth", t), 0) <= depth_max * num_patches:
      return True
  return False


def partial_prompt_share(
  recipe: SequenceRecipe, samples: int = 2000, frames: int = 8, seed: int = 0, flow_max=0.25, depth_max=0.15
) -> dict:
  """{"share": fraction of sequences that are partial-dynamics prompts, "by_mode": {mode: share}}."""
  rng = np.random.default_rng(seed)
  has = {"rgb": True, "depth": True, "flow": True}
  p = recipe.vocab.num_patches
  hits, per_mode, seen = 0, {}, {}
  for _ in range(samples):
    plan = recipe.plan(rng, frames, has)
    hit = is_partial_prompt(plan, p, flow_max, depth_max)
    hits += hit
    seen[plan.mode] = seen.get(plan.mode, 0) + 1
    per_mode[plan.mode] = per_mode.get(plan.mode, 0) + hit
  return {
    "share": hits / samples,
    "by_mode": {m: per_mode[m] / seen[m] for m in sorted(seen)},
    "mode_share": {m: seen[m] / samples for m in sorted(seen)},
  }
