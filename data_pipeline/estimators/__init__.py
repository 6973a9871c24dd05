"""Depth, flow and poses where a dataset lacks them; one interface per quantity, chosen by spec.

    est = ClipEstimators.from_specs(depth="depth_anything:/models/da2", flow="dis", poses="colmap")
    clip = complete_clip(clip, est)

`complete_clip` fills what a converted clip misses, in this order:
1. poses: from the pose estimator (pycolmap) when the source has none;
2. depth: from the depth estimator when the source has none, then tied to the poses' unit
   frame by frame with the NVS scale alignment (`scale_alignment.align_scale`, flow from the
   flow estimator), so geometry computed from depth and poses is consistent;
3. normalisation: depth and translations divided by the clip's nearest depth
   (`depth_normalization`: the codec's disparity then has maximum 0.6);
4. flow: for a static scene with depth and poses, geometric (`geometric_flow`, exact, with
   its validity mask); otherwise from the flow estimator; or none.
The clip's meta records each source (`pose_source`, `depth_source`, `flow_source`,
`depth_unit_scale`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from data_pipeline.clip_format import Clip
from data_pipeline.estimators.depth import DepthEstimator, make_depth_estimator
from data_pipeline.estimators.depth_normalization import normalize_clip
from data_pipeline.estimators.flow import FlowEstimator, make_flow_estimator
from data_pipeline.estimators.geometric_flow import clip_static_flow
from data_pipeline.estimators.poses import PoseEstimator, make_pose_estimator
from data_pipeline.estimators.scale_alignment import FlowPair, ScaleAlignmentError, align_scale

log = logging.getLogger(__name__)
FLOW_SOURCES = ("auto", "geometric", "estimator", "none")


class EstimationError(ValueError):
  """A clip that lacks a field no configured estimator can supply (names clip and field)."""


@dataclasses.dataclass
class ClipEstimators:
  depth: DepthEstimator | None = None  # used where the source has no depth
  flow: FlowEstimator | None = None  # flow where it is not geometric; aligns estimated depth
  poses: PoseEstimator | None = None  # used where the source has no poses
  flow_source: str = "auto"  # auto: geometric when depth and poses exist, else the estimator
  normalize_depth: bool = True
  near_percentile: float = 0.0  # 0: the nearest depth exactly (the paper's maximum)
  depth_rtol: float = 0.05  # covisibility test of geometric flow

  def __post_init__(self):
    if self.flow_source not in FLOW_SOURCES:
      raise ValueError(f"flow_source must be one of {FLOW_SOURCES}, got {self.flow_source!r}")

  @classmethod
  def from_specs(cls, depth: str = "", flow: str = "dis", poses: str = "", **kw) -> ClipEstimators:
    return cls(make_depth_estimator(depth), make_flow_estimator(flow), make_pose_estimator(poses), **kw)


def _translates(poses: np.ndarray) -> bool:
  c = poses[:, :3, 3]
  return float(np.ptp(c, axis=0).max()) > 1e-9


def align_estimated_depth(depth, rgb, K, poses, flow_estimator, cache: dict) -> tuple[np.ndarray, dict]:
  """Per-frame scale s_t so that s_t * depth[t] agrees with the poses (flow of t -> t+1, last: t -> t-1)."""
  T = len(depth)
  scales, residuals, failures = [], [], {}
  for t in range(T):
    u = t + 1 if t + 1 < T else t - 1
    if (t, u) not in cache:
      cache[(t, u)] = flow_estimator(rgb[t], rgb[u])
    flow, valid = cache[(t, u)]
    try:
      fit = align_scale(depth[t], K, poses[t], [FlowPair(poses[u], flow, valid)])
    except ScaleAlignmentError as e:
      failures[t] = str(e)
      scales.append(np.nan)
      residuals.append(np.nan)
      continue
    scales.append(fit.scale)
    residuals.append(fit.residual_px)
  s = np.asarray(scales)
  if np.all(np.isnan(s)):
    if _translates(poses):
      raise EstimationError(f"scale alignment failed on every frame: {failures}")
    s[:] = 1.0  # no translation: any scale explains the images; keep the estimator's unit
  s = np.where(np.isnan(s), np.nanmedian(s), s)
  info = {"scales": s.tolist(), "residual_px": residuals, "failed_frames": sorted(failures)}
  return (depth * s[:, None, None].astype(np.float32)).astype(np.float32), info


def complete_clip(clip: Clip, est: ClipEstimators) -> Clip:
  """Fill poses, depth, normalisation and flow of `clip` (see the module docstring)."""
  meta, K, rgb = dict(clip.meta), clip.K, clip.rgb
  poses, depth, flow, flow_valid = clip.poses, clip.depth, clip.flow, clip.flow_valid
  if poses is None:
    if est.poses is None:
      raise EstimationError(f"clip {clip.name!r}: no poses in the source and no pose estimator (poses='colmap')")
    poses, K = est.poses(rgb, K)
    meta["pose_source"] = est.poses.name
  else:
    meta.setdefault("pose_source", "dataset")
  cache: dict = {}
  if depth is None and est.depth is not None:
    depth = est.depth(rgb)
    meta.update(depth_source=est.depth.name, depth_kind=est.depth.kind)
    if _translates(poses):
      if est.flow is None:
        raise EstimationError(f"clip {clip.name!r}: estimated depth needs a flow estimator to align its scale")
      depth, meta["depth_alignment"] = align_estimated_depth(depth, rgb, K, poses, est.flow, cache)
  elif depth is not None:
    meta.setdefault("depth_source", "dataset")
  if depth is not None and est.normalize_depth:
    depth, poses, s = normalize_clip(depth, poses, est.near_percentile)
    meta["depth_unit_scale"] = float(s) * float(meta.get("depth_unit_scale", 1.0))
  mode = est.flow_source
  if mode == "auto":
    mode = "geometric" if depth is not None else ("estimator" if est.flow is not None else "none")
  if flow is None and mode == "geometric":
    if depth is None:
      raise EstimationError(f"clip {clip.name!r}: geometric flow needs depth (none in the source, no depth estimator)")
    flow, flow_valid = clip_static_flow(depth, K, poses, est.depth_rtol)
    meta["flow_source"] = "geometric"
  elif flow is None and mode == "estimator":
    if est.flow is None:
      raise EstimationError(f"clip {clip.name!r}: flow_source='estimator' but no flow estimator is configured")
    pairs = [cache.get((t, t + 1)) or est.flow(rgb[t], rgb[t + 1]) for t in range(len(rgb) - 1)]
    flow, flow_valid = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    meta["flow_source"] = est.flow.name
  return dataclasses.replace(clip, K=K, poses=poses, depth=depth, flow=flow, flow_valid=flow_valid, meta=meta)
