"""Flow between any two frames of a clip, as Gamma gives it to Psi at simulation time.

Clips store flow between adjacent frames only (t -> t+1), with the synthetic world's
visibility test (a pixel's flow is valid only where it lands visible in frame t+1). At
simulation time Psi is conditioned on Gamma's flow instead (geometry.conditioning.
reproject_flow): every source pixel of known motion, back-projected, moved by its object's
SE(3) and re-projected, whether or not it lands inside the target frame or is hidden there.
A token store built for the simulator holds that flow (`data.flow_gaps`, for gaps 1..G):
the same quantity the model is prompted with, over the jumps rollouts and the benchmark ask.

A clip can give it when it has depth and poses, and either object poses (the synthetic
world: every object's motion is known) or `static=True` with no object poses (the camera
alone moves). Otherwise the motion of some pixel is unknown and `flow_between` returns None.
"""

from __future__ import annotations

import numpy as np

from geometry.conditioning import reproject_flow
from geometry.flow_reference import static_flow


def can_compute(clip, static: bool = False) -> bool:
  if clip.depth is None or clip.poses is None or clip.K is None:
    return False
  if getattr(clip, "meta", {}).get("deformable"):  # a cloth moves by no SE(3): keep its simulated flow
    return False
  return clip.object_poses is not None or static


def flow_between(clip, t0: int, t1: int, static: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
  """(flow (H, W, 2) float32 in pixels, valid (H, W) bool) from frame t0 to frame t1, or None.

  valid: the pixel has depth, known motion and lands in front of the target camera (Gamma's
  rule); flow is 0 elsewhere.
  """
  if not can_compute(clip, static):
    return None
  T = clip.rgb.shape[0]
  if not (0 <= t0 < T and 0 <= t1 < T and t0 != t1):
    raise ValueError(f"frames ({t0}, {t1}) of a {T}-frame clip: need two distinct frames in range")
  depth = np.where(np.isfinite(clip.depth[t0]), clip.depth[t0], 0.0).astype(np.float64)
  valid = depth > 0
  if clip.object_poses is not None:
    motions = clip.motions(t0, t1)
    seg = clip.seg[t0] if clip.seg is not None else np.zeros(depth.shape, np.int32)
    if not set(np.unique(seg[valid]).tolist()) <= set(motions):
      return None  # a label without a pose: its motion is unknown
    return reproject_flow(depth, valid, seg, np.asarray(clip.K, np.float64), clip.poses[t0], clip.poses[t1], motions)
  return static_flow(depth, np.asarray(clip.K, np.float64), clip.poses[t0], clip.poses[t1])  # static scene


def static_flow_between(clip, t0: int, t1: int) -> tuple[np.ndarray, np.ndarray] | None:
  """(flow, valid) of frame t0's pixels held still in the world, into frame t1
  (geometry.flow_reference.static_flow), or None for a clip without depth or poses."""
  if clip.depth is None or clip.poses is None or clip.K is None:
    return None
  return static_flow(clip.depth[t0], np.asarray(clip.K, np.float64), clip.poses[t0], clip.poses[t1])
