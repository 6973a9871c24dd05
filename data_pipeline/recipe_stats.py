"""How often the training recipe produces partial-dynamics prompts, and hole-filling queries.

A training sequence *looks like* a partial-dynamics prompt (simulator/partial.py) when some
later frame has flow on only a few patches and very sparse depth: its flow segment keeps at
most `flow_max` of the patches and its depth segment at most `depth_max`. The recipe keeps
random patches (not whole objects), so this is the patch-count side of those prompts.

    share = partial_prompt_share(SequenceRecipe.from_config(config), samples=2000)

With rendered target-RGB evidence (data.rgb_evidence), the target slot's RGB patches Gamma
does not render are the queries Psi learns to fill; `evidence_queries` counts, on sequences
built from a token store, how many of them sit next to a rendered patch (hole filling from
rendered neighbours, issue #23's "Psi's own part") and how many are further inside a hole.

    stats = evidence_queries(SequenceBuilder(store, recipe, seed=0), samples=500)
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


def _next_to(patches: np.ndarray, of: np.ndarray, grid: int) -> np.ndarray:
  """(k,) bool: which raster patch indices `patches` have a patch of `of` among their 8 neighbours."""
  near = np.zeros((grid + 2, grid + 2), bool)
  rows, cols = np.divmod(np.asarray(of, np.int64), grid)
  for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
      near[rows + 1 + dy, cols + 1 + dx] = True
  rows, cols = np.divmod(np.asarray(patches, np.int64), grid)
  return near[rows + 1, cols + 1]


def evidence_queries(builder, samples: int = 500, epoch: int = 0) -> dict:
  """Over `samples` sequences of a SequenceBuilder (of `epoch`, its first usable clips in
  turn): the share with rendered target-RGB evidence and, over those, per sequence, the mean
  number of evidence patches, of supervised target-RGB queries, and of those queries next to
  an evidence patch (8-neighbourhood); `query_share_next_to_evidence` is the last over the
  second, pooled, and `rgb_token_share_next_to_evidence` their share of every supervised RGB
  patch in all `samples` sequences."""
  grid = int(round(np.sqrt(builder.vocab.num_patches)))
  n = len(builder.usable_clips)
  if not n:
    raise ValueError("the builder's store has no usable clip")
  with_evidence = evidence = queries = near = rgb_supervised = 0
  for i in range(int(samples)):
    clip = int(builder.usable_clips[i % n])
    plan = builder.plan(epoch, i, clip)
    pair = builder.rgb_evidence_pair(plan, clip)
    segments = builder.segments(plan, clip)
    rgb_supervised += sum(len(idx) for m, _, idx, _, sup in segments if m == "rgb" and sup)
    if pair is None:
      continue
    target = pair[1]
    rendered = [idx for m, t, idx, _, sup in segments if m == "rgb" and t == target and not sup]
    asked = [idx for m, t, idx, _, sup in segments if m == "rgb" and t == target and sup]
    if not rendered:
      continue  # the render covered no patch of this pair reliably: no evidence in the sequence
    with_evidence += 1
    evidence += len(rendered[0])
    for idx in asked:
      queries += len(idx)
      near += int(_next_to(idx, rendered[0], grid).sum())
  per = max(with_evidence, 1)
  return {
    "samples": int(samples),
    "share_with_evidence": with_evidence / samples,
    "evidence_patches": evidence / per,
    "target_queries": queries / per,
    "queries_next_to_evidence": near / per,
    "query_share_next_to_evidence": near / max(queries, 1),
    "rgb_token_share_next_to_evidence": near / max(rgb_supervised, 1),
    "num_patches": builder.vocab.num_patches,
  }
