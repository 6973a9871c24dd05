"""Flow tokens relative to a still world (`data.flow_reference="static"`; beyond the paper).

The paper's flow tokens are image flow: where each source pixel lands in the target. Most of
that is the camera's motion, which the geometry knows exactly from the source depth and the two
poses. The part it does not know is an object's own motion. With reference "static" the flow
codes hold the flow minus the *static flow*, the flow the same pixel would have if its point
stood still in the world:

    tokens = flow - static_flow(depth, K, pose, target_pose)      where both are defined
    flow   = decoded + static_flow                                 where the static flow is

so zero codes mean "still in the world", not "still on the screen". What Psi is asked for in
partial dynamics, the flow of the objects whose motion nobody gave, is then only their own
motion; the camera's share of it comes from Gamma (docs/design.md §8). The token store
(data_pipeline/preprocess.py) and the simulator apply the same two functions, so the codes
mean the same in training and at rollout time. Where a pixel has no depth (or lands behind
the target camera) the static flow is undefined and the tokens are the image flow.
"""

from __future__ import annotations

import numpy as np

from geometry.conditioning import reproject_flow

REFERENCES = ("image", "static")


def check_reference(reference: str) -> str:
  if reference not in REFERENCES:
    raise ValueError(f"flow_reference must be one of {REFERENCES}, got {reference!r}")
  return reference


def static_flow(depth: np.ndarray, K: np.ndarray, pose: np.ndarray, target_pose: np.ndarray):
  """(flow (H, W, 2) float32, valid (H, W) bool): each source pixel's point, held still in the
  world, re-projected into the target camera (Gamma's flow of a static scene)."""
  depth = np.asarray(depth, np.float64)
  depth = np.where(np.isfinite(depth), depth, 0.0)
  valid = depth > 0
  seg = np.zeros(depth.shape, np.int32)
  return reproject_flow(depth, valid, seg, np.asarray(K, np.float64), pose, target_pose, None)


def relative_to_static(flow: np.ndarray, valid: np.ndarray, static: np.ndarray, static_valid: np.ndarray):
  """Image flow -> the tokens' flow: flow - static where both are defined, the flow elsewhere
  (0 where it is undefined, as the image-flow tokens have it)."""
  both = np.asarray(valid, bool) & np.asarray(static_valid, bool)
  flow = np.where(np.asarray(valid, bool)[..., None], flow, 0.0)
  return np.where(both[..., None], flow - static, flow).astype(np.float32)


def absolute_from_static(relative: np.ndarray, static: np.ndarray, static_valid: np.ndarray) -> np.ndarray:
  """The tokens' flow (decoded, any leading sample axes) -> image flow: + static where defined."""
  return np.where(np.asarray(static_valid, bool)[..., None], relative + static, relative).astype(np.float32)
