"""Flow between any two frames of a clip, from its geometry (depth, cameras, object poses).

Clips store flow between adjacent frames only (t -> t+1). A rollout or an evaluation asks
Psi for jumps of several frames, whose flow Gamma computes from geometry; so the token store
can hold flow over longer gaps too (`data.flow_gaps`), computed here with the same analytic
rule as the synthetic world's adjacent flow (data_pipeline.synthetic.flow.forward_flow):
each pixel's 3D point moved by its object's SE(3), projected, depth- and label-tested.

A clip can give it when it has depth and poses, and either object poses (the synthetic
world: every object's motion is known) or no object labels at all and `static=True` (a
static scene: the camera alone moves). Otherwise the motion of some pixel is unknown and
`flow_between` returns None.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.synthetic.flow import forward_flow


def can_compute(clip, static: bool = False) -> bool:
  if clip.depth is None or clip.poses is None or clip.K is None:
    return False
  return clip.object_poses is not None or static


def flow_between(clip, t0: int, t1: int, static: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
  """(flow (H, W, 2) float32 in pixels, valid (H, W) bool) from frame t0 to frame t1, or None."""
  if not can_compute(clip, static):
    return None
  T = clip.rgb.shape[0]
  if not (0 <= t0 < T and 0 <= t1 < T and t0 != t1):
    raise ValueError(f"frames ({t0}, {t1}) of a {T}-frame clip: need two distinct frames in range")
  depth0 = np.where(np.isfinite(clip.depth[t0]), clip.depth[t0], 0.0)
  depth1 = np.where(np.isfinite(clip.depth[t1]), clip.depth[t1], 0.0)
  if clip.object_poses is not None:
    motions = clip.motions(t0, t1)
    seg0 = clip.seg[t0] if clip.seg is not None else np.zeros(depth0.shape, np.int32)
    seg1 = clip.seg[t1] if clip.seg is not None else np.zeros(depth1.shape, np.int32)
    known = set(motions)
    if not set(np.unique(seg0).tolist()) <= known:
      return None  # a label without a pose: its motion is unknown
  else:
    motions = {0: np.eye(4)}
    seg0 = seg1 = np.zeros(depth0.shape, np.int32)
  return forward_flow(depth0, seg0, depth1, seg1, clip.K, clip.poses[t0], clip.poses[t1], motions)
