"""The simulator as a predictor of the evaluation harness (docs/interfaces.md "## Evaluation").

    predictor = SimulatorPredictor(simulator)          # name "p3sim"
    predictors.register("p3sim", factory)              # experiments/rollout.py registers one

One step from source view 0 to the target camera: Gamma from view 0 (or, for a static
scene with several views, from the scene memory after integrating every view, view 0
last), then the
pathway of Simulator.step; items whose motion is partly unknown (a source label without a
motion, or point displacements) go through PartialDynamics (the undriven flow sampled,
labels moved by it). Items at another (square) resolution are resampled to the
model's (K scaled with the image) and the prediction back. The sample key is derived
from the item's name, so a rerun reproduces every image.
"""

from __future__ import annotations

import zlib

import numpy as np

from geometry import SceneMemory
from p3sim_jax.eval.image_io import resize_nearest, resize_rgb, scale_intrinsics
from p3sim_jax.eval.items import ItemError, Prediction, PredictorInput
from p3sim_jax.simulator.frame import check_frame


def _is_partial(inputs: PredictorInput, seg) -> bool:
  """Point displacements given, or a source label without a motion (unknown dynamics)."""
  if inputs.point_displacements is not None:
    return True
  if inputs.motions is None or seg is None:
    return False
  return bool(set(int(v) for v in np.unique(seg)) - set(inputs.motions))


class SimulatorPredictor:
  def __init__(self, simulator, *, seed: int = 0, name: str = "p3sim"):
    self.simulator, self.seed, self.name = simulator, int(seed), name
    self._partial = None  # PartialDynamics, made on the first partial item

  def _partial_step(self, source, inputs: PredictorInput, K, scale: float, key: int):
    from p3sim_jax.simulator.partial import PartialDynamics, PointPrompt

    if self._partial is None:
      self._partial = PartialDynamics(self.simulator)
    points = None
    if inputs.point_displacements is not None:
      points = PointPrompt(np.asarray(inputs.points, np.float64) * scale, np.asarray(inputs.point_displacements))
    try:
      return self._partial.step(source, inputs.target_pose, inputs.motions, points, key=key)
    except ValueError as e:
      raise ItemError(f"item {inputs.name!r}: {e}") from e

  def predict(self, inputs: PredictorInput) -> Prediction:
    sim = self.simulator
    if inputs.source_depth is None:
      raise ItemError(
        f"item {inputs.name!r}: p3sim needs source depth (the benchmark's or a depth file); the item has none"
      )
    V, H, W, _ = inputs.source_rgb.shape
    if H != W:
      raise ItemError(f"item {inputs.name!r}: p3sim works on square images, got {H}x{W}")
    n = sim.image_size
    s = n / W
    K = scale_intrinsics(inputs.K, s, s) if n != W else np.asarray(inputs.K, np.float64)
    rgb = [resize_rgb(inputs.source_rgb[v], n, n) for v in range(V)]
    depth = [resize_nearest(inputs.source_depth[v], n, n).astype(np.float32) for v in range(V)]
    seg = None if inputs.source_seg is None else resize_nearest(inputs.source_seg, n, n).astype(np.int32)
    try:
      source = check_frame(rgb[0], depth[0], K, inputs.source_poses[0], seg, size=n)
    except ValueError as e:
      raise ItemError(f"item {inputs.name!r}: {e}") from e
    cond = None
    if V > 1 and inputs.motions is None:  # static scene: every view's geometry, view 0 last (its flow)
      memory = SceneMemory(sim.config.memory)
      for v in list(range(1, V)) + [0]:
        memory.integrate(depth[v], K, inputs.source_poses[v], seg if v == 0 else None, None)
      cond = memory.geometrize(inputs.target_pose, inputs.motions)
    key = (self.seed * 1_000_003 + zlib.crc32(inputs.name.encode())) % (1 << 31)
    if _is_partial(inputs, seg):  # some motion unknown: the partial-dynamics pathway (flow sampled)
      out = self._partial_step(source, inputs, K, s, key)
      pred_rgb, pred_depth, pred_seg = out.rgb[0], out.depth[0], None if out.seg is None else out.seg[0]
    else:
      out = sim.step(source, inputs.target_pose, inputs.motions, key=key, conditioning=cond)
      pred_rgb, pred_depth, pred_seg = out.rgb[0], out.depth[0], out.seg
    holes = ~out.conditioning.depth_valid
    if n != W:
      pred_rgb = resize_rgb(pred_rgb, H, W)
      pred_depth = resize_nearest(pred_depth, H, W)
      pred_seg = None if pred_seg is None else resize_nearest(pred_seg, H, W)
      holes = resize_nearest(holes, H, W)
    return Prediction(
      rgb=np.clip(pred_rgb, 0, 1).astype(np.float32),
      depth=pred_depth.astype(np.float32),
      seg=None if pred_seg is None else pred_seg.astype(np.int32),
      holes=holes,
    )
