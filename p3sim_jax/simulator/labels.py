"""Target-frame object labels for a predicted frame (edit adherence, the next step's seg).

Where Gamma's target ray first hits an object's surface, that object's label (exact, from
the moved geometry). Elsewhere (disocclusions, unknown geometry) the source labels
forward-splatted along the motion with a z-buffer, holes filled from the background side
(what a move reveals is almost always what was behind).
"""

from __future__ import annotations

import numpy as np

from geometry.conditioning import HIT_SURFACE, HIT_UNKNOWN_SURFACE, Conditioning
from geometry.forward_warp import forward_warp
from p3sim_jax.simulator.frame import Frame


def target_labels(cond: Conditioning, source: Frame, target_pose: np.ndarray, motions) -> np.ndarray | None:
  """(H, W) int32 labels of the target frame, or None when the source has no labels."""
  if source.seg is None:
    return None
  warp = forward_warp(
    source.rgb[None],
    source.depth[None],
    source.K,
    source.pose[None],
    target_pose,
    seg=source.seg,
    motions=motions,
    fill="background",
  )
  labels = warp.seg.astype(np.int32)
  hit = np.isin(cond.hit_kind, (HIT_SURFACE, HIT_UNKNOWN_SURFACE)) & (cond.hit_label >= 0)
  labels[hit] = cond.hit_label[hit].astype(np.int32)
  return labels
