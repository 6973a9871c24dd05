"""The NVS scale alignment: one scalar that puts known camera motion and estimated depth in one unit.

Monocular depth comes in its own unit; the benchmark's (or dataset's) poses in theirs. For
a candidate scale s, the depth s * D of a source frame is back-projected with its pose and
re-projected into another frame of the same (static) video; the induced flow is compared
with an estimated optical flow on covisible pixels (where the flow estimator trusts itself,
the depth is valid and the flow lands inside the other frame). s minimises the mean
truncated end-point error, summed over all given frame pairs (supplementary, "Inference
settings": depth warped under candidate scales against UFM flow on the ground-truth video).

The induced flow is cheap in s: camera-1 coordinates are s * A + B with A = R_rel D r and
B = t_rel, so a log-spaced grid over six decades followed by a bounded 1-D refinement is
exact enough (1e-4 relative) and robust to the cost's flat far ends.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import minimize_scalar

from geometry.camera import pixel_rays
from geometry.validation import check_depth, check_intrinsics, check_se3


class ScaleAlignmentError(ValueError):
  """No scale can be recovered (no translation, no covisible pixel, bad input)."""


@dataclasses.dataclass(frozen=True)
class FlowPair:
  """Estimated flow from the source frame into a frame seen from `target_pose`."""

  target_pose: np.ndarray  # (4, 4) world-from-camera
  flow: np.ndarray  # (H, W, 2) float (dx, dy), source -> target
  valid: np.ndarray  # (H, W) bool, where the estimate is trusted


@dataclasses.dataclass(frozen=True)
class ScaleFit:
  scale: float  # depth_in_pose_units = scale * depth_estimate
  residual_px: float  # mean truncated end-point error at the optimum
  pixels: int  # covisible pixels used (all pairs)
  covisible_fraction: float  # of the source's valid-depth pixels, averaged over pairs


class _Pair:
  """Precomputed terms of one pair: camera-1 coordinates are s * A + B on the covisible pixels."""

  def __init__(self, rays, depth, valid_depth, K, pose, pair: FlowPair, shape):
    T1 = check_se3("target_pose", pair.target_pose)
    flow = np.asarray(pair.flow, np.float64)
    if flow.shape != (*shape, 2) or np.asarray(pair.valid).shape != shape:
      raise ScaleAlignmentError(f"flow {flow.shape} / valid {np.asarray(pair.valid).shape} must be {shape}(, 2)")
    h, w = shape
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    tx, ty = cols + flow[..., 0], rows + flow[..., 1]
    covis = np.asarray(pair.valid, bool) & valid_depth & np.all(np.isfinite(flow), -1)
    covis &= (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    self.fraction = covis.sum() / max(valid_depth.sum(), 1)
    R_rel = T1[:3, :3].T @ pose[:3, :3]
    self.B = T1[:3, :3].T @ (pose[:3, 3] - T1[:3, 3])
    self.A = (rays[covis] * depth[covis, None]) @ R_rel.T
    self.target = np.stack([tx[covis], ty[covis]], -1)
    self.K = K

  def cost(self, s: float, truncate: float) -> tuple[float, int]:
    p = s * self.A + self.B
    z = p[:, 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    u = self.K[0, 0] * p[:, 0] / zs + self.K[0, 2]
    v = self.K[1, 1] * p[:, 1] / zs + self.K[1, 2]
    epe = np.hypot(u - self.target[:, 0], v - self.target[:, 1])
    return float(np.where(front, np.minimum(epe, truncate), truncate).sum()), len(z)


def align_scale(
  depth: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  pairs: list[FlowPair],
  **kw,
) -> ScaleFit:
  """The scalar s such that depth s * `depth` and the poses best explain the flows in `pairs`."""
  return align_scene_scale(K, [(depth, pose, pairs)], **kw)


def align_scene_scale(
  K: np.ndarray,
  views: list[tuple[np.ndarray, np.ndarray, list[FlowPair]]],
  *,
  truncate_px: float = 8.0,
  search: tuple[float, float] = (1e-3, 1e3),
  grid: int = 241,
) -> ScaleFit:
  """One scale for a scene: views are (depth, world-from-camera pose, flow pairs from that view)."""
  K = check_intrinsics(K)
  terms = []
  for v, (depth, pose, pairs) in enumerate(views):
    depth, valid = check_depth(depth, f"depth of view {v}")
    pose = check_se3(f"pose of view {v}", pose)
    rays = pixel_rays(depth.shape, K)
    terms += [_Pair(rays, depth.astype(np.float64), valid, K, pose, p, depth.shape) for p in pairs]
  if not terms:
    raise ScaleAlignmentError("no flow pair to align against")
  n = sum(len(t.A) for t in terms)
  if n == 0:
    raise ScaleAlignmentError("no covisible pixel: the flow is invalid wherever the depth is valid")
  baseline = max(np.linalg.norm(t.B) for t in terms)
  if baseline < 1e-9:
    raise ScaleAlignmentError("the cameras do not translate: pure rotation leaves the scale undetermined")

  def cost(log_s: float) -> float:
    return sum(t.cost(float(np.exp(log_s)), truncate_px)[0] for t in terms) / n

  lo, hi = np.log(search[0]), np.log(search[1])
  logs = np.linspace(lo, hi, grid)
  costs = np.array([cost(x) for x in logs])
  k = int(np.argmin(costs))
  a, b = logs[max(k - 1, 0)], logs[min(k + 1, grid - 1)]
  res = minimize_scalar(cost, bounds=(a, b), method="bounded", options={"xatol": 1e-6})
  best = float(res.x) if res.fun <= costs[k] else float(logs[k])
  return ScaleFit(
    scale=float(np.exp(best)),
    residual_px=float(cost(best)),
    pixels=int(n),
    covisible_fraction=float(np.mean([t.fraction for t in terms])),
  )
