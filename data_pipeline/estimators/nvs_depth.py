"""Source depth for NVS benchmarks that ship none: monocular depth, scaled to the poses per scene.

    provider = EstimatedSourceDepth(depth_estimator, flow_estimator, neighbours=2)
    SevaBenchmark(root, views, size, source_depth=provider)

For a scene's source views, the depth estimator predicts depth in its own unit; for each
source view the `neighbours` frames of the scene's video nearest to it (by index in the
sorted frame list) give estimated flows from the source view; one scalar per scene then
makes the depth agree with the benchmark's camera motion (`scale_alignment`, as the paper
does with UFM flow on the ground-truth video; those frames may include test views, whose
pixels only fix this one number). Results are cached per scene and set of source views.
"""

from __future__ import annotations

import logging

import numpy as np

from data_pipeline.estimators.depth import DepthEstimator
from data_pipeline.estimators.flow import FlowEstimator
from data_pipeline.estimators.scale_alignment import FlowPair, align_scene_scale

log = logging.getLogger(__name__)


class EstimatedSourceDepth:
  def __init__(self, depth: DepthEstimator, flow: FlowEstimator, neighbours: int = 2):
    if neighbours < 1:
      raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    self.depth, self.flow, self.neighbours = depth, flow, neighbours
    self._cache: dict = {}

  def neighbour_ids(self, source: int, count: int) -> list[int]:
    others = sorted((i for i in range(count) if i != source), key=lambda i: (abs(i - source), i))
    return others[: self.neighbours]

  def __call__(self, scene, source_ids: list[int], sources: list[tuple], size: int) -> tuple[np.ndarray, dict]:
    """((V, H, W) z-depth in the scene's pose unit, meta) for the sources [(rgb, K, T_wc, _), ...]."""
    key = (scene.name, tuple(source_ids), size)
    if key in self._cache:
      return self._cache[key]
    rgb = np.stack([s[0] for s in sources])
    K = sources[0][1]
    raw = self.depth(rgb)
    views, used = [], {}
    for v, (src, (img, _, T, _)) in enumerate(zip(source_ids, sources)):
      pairs = []
      for j in self.neighbour_ids(src, len(scene.frames)):
        rgb_j, K_j, T_j, _ = scene.load_frame(j, size)
        if not np.allclose(K_j, K, rtol=1e-6, atol=1e-6):
          continue  # another camera: its pixels do not follow from this K
        pairs.append(FlowPair(T_j, *self.flow(img, rgb_j)))
        used.setdefault(int(src), []).append(int(j))
      views.append((raw[v], T, pairs))
    fit = align_scene_scale(K, views)
    meta = {
      "depth_estimator": self.depth.name,
      "flow_estimator": self.flow.name,
      "scale": fit.scale,
      "scale_residual_px": fit.residual_px,
      "scale_pixels": fit.pixels,
      "scale_frames": used,
    }
    log.info(
      "scene %s: depth scale %.4g (residual %.2f px on %d px)", scene.name, fit.scale, fit.residual_px, fit.pixels
    )
    out = ((raw * np.float32(fit.scale)).astype(np.float32), meta)
    self._cache[key] = out
    return out
