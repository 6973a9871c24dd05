"""A picture of training sequences: what the allocator and the layout rules produce.

Top: one strip per example sequence, a column per token, coloured by modality (hue) and
frame slot (shade); pointers darker; tokens that are never targets (pointers, the first
frame) drawn faded. Bottom: for the example with the most segments, each segment's kept patches on the
patch grid, numbered by their position in the sequence.
"""

from __future__ import annotations

import numpy as np

BASE = {"rgb": (0.85, 0.25, 0.2), "depth": (0.2, 0.45, 0.85), "flow": (0.2, 0.7, 0.3)}


def _colours(vocab, ex):
  m_idx = (ex["modality"] - 1) // 2
  slot = ex["positions"][:, 2]
  is_ptr = ex["modality"] % 2 == 1
  base = np.array([BASE[m] for m in vocab.modalities])[m_idx]
  shade = 1.0 - 0.45 * slot / max(1, vocab.max_frames - 1)
  rgb = base * shade[:, None]
  rgb = np.where(is_ptr[:, None], rgb * 0.55, rgb)
  faded = ex["loss_weights"] == 0
  return np.where(faded[:, None], 0.55 * rgb + 0.45, rgb)


def write_sequence_figure(path: str, builder, count: int = 8, epoch: int = 0) -> str:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  v = builder.vocab
  plans, examples = [], []
  for i in range(count):
    clip = i % len(builder.usable_clips)
    plan = builder.plan(epoch, i, int(builder.usable_clips[clip]))
    plans.append(plan)
    examples.append(builder.build(plan, int(builder.usable_clips[clip])))
  pick = int(np.argmax([len(p.segments) for p in plans]))  # the richest layout
  first = plans[pick]
  nseg = len(first.segments)
  fig = plt.figure(figsize=(max(10, 1.6 * nseg), 0.45 * count + 3.2))
  gs = fig.add_gridspec(2, nseg, height_ratios=[0.45 * count, 2.4])
  ax = fig.add_subplot(gs[0, :])
  ax.imshow(np.stack([_colours(v, ex) for ex in examples]), aspect="auto", interpolation="nearest")
  ax.set_yticks(range(count))
  ax.set_yticklabels([f"{p.mode} f={list(map(int, p.frames))}" for p in plans], fontsize=7)
  ax.set_xlabel(
    f"token (length {builder.recipe.length}); hue = modality (rgb red, depth blue, flow green),\n"
    f"shade = frame slot, dark = pointer, faded = never a target",
    fontsize=8,
  )
  for i, (m, t) in enumerate(first.segments):
    a = fig.add_subplot(gs[1, i])
    grid = np.full(v.num_patches, np.nan)
    grid[first.patches[i]] = np.arange(len(first.patches[i]))
    a.imshow(grid.reshape(v.grid, v.grid), cmap="viridis", interpolation="nearest")
    a.set_title(f"{i}: {m} t={t}\n{int(first.counts[i])}/{v.num_patches} kept", fontsize=8)
    a.set_xticks([])
    a.set_yticks([])
  fig.suptitle(
    f"training sequences (top); segments of row {pick}: kept patches coloured by order (blank = dropped)", fontsize=9
  )
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path
