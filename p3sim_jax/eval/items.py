"""What a benchmark hands to a predictor, what a predictor returns, and what is scored.

`EvalItem` is one scored case. `EvalItem.request()` strips everything a predictor must not
see (the target image and ground-truth masks); `Prediction` is its answer. All arrays follow
docs/design.md §3: images float32 in [0, 1], poses world-from-camera (OpenCV), z-depth, int32
labels with 0 = background, motions as {label: world-frame SE(3)}.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from p3sim_jax.eval.poses import check_se3


class ItemError(ValueError):
  """An item or prediction that violates the contract (names the item and the field)."""


@dataclasses.dataclass
class PredictorInput:
  """Everything a predictor may use to produce the target view.

  source_rgb:   (V, H, W, 3) the observed view(s); view 0 is the primary source.
  source_poses: (V, 4, 4) world-from-camera.
  K:            (3, 3) intrinsics shared by source and target, at the item's resolution.
  target_pose:  (4, 4) world-from-camera of the view to predict.
  source_depth: (V, H, W) z-depth, 0 = unknown; None when the benchmark has none.
  source_seg:   (H, W) int32 object labels in view 0 (0 = background); None for pure NVS.
  motions:      {label: 4x4 world-frame SE(3)} moving each object source -> target; a label
                missing from the dict has unknown motion; None = static scene.
  points:       (N, 2) (x, y) pixel prompts on the edited object in view 0, if any.
  point_displacements: (N, 3) world displacement (source -> target) of each point, when the
                points are partial-dynamics prompts (e.g. a grasp); None otherwise.
  """

  name: str
  source_rgb: np.ndarray
  source_poses: np.ndarray
  K: np.ndarray
  target_pose: np.ndarray
  source_depth: np.ndarray | None = None
  source_seg: np.ndarray | None = None
  motions: dict[int, np.ndarray] | None = None
  points: np.ndarray | None = None
  point_displacements: np.ndarray | None = None

  @property
  def size(self) -> tuple[int, int]:
    return self.source_rgb.shape[1], self.source_rgb.shape[2]


@dataclasses.dataclass
class Prediction:
  """A predictor's answer. Only `rgb` is required.

  rgb:   (H, W, 3) float32 in [0, 1] (scored after an 8-bit round trip, like a PNG).
  depth: (H, W) predicted target z-depth, 0 = unknown.
  seg:   (H, W) int32 predicted target labels (same ids as `PredictorInput.source_seg`);
         used by the "predictor" mask source for edit adherence.
  holes: (H, W) bool, pixels the predictor had no evidence for (warping baselines).
  """

  rgb: np.ndarray
  depth: np.ndarray | None = None
  seg: np.ndarray | None = None
  holes: np.ndarray | None = None


@dataclasses.dataclass
class EvalItem:
  """One scored case: the predictor's input plus the ground truth.

  target_rgb:    (H, W, 3) ground-truth target view.
  target_seg:    (H, W) int32 exact target labels (synthetic data), else None.
  edit_labels:   labels of the edited (moved) objects, scored by edit adherence; empty
                 for pure NVS.
  target_points: (N, 2) (x, y) prompts on the edited object in the target (3DEditBench).
  source_points: (N, 2) the same object points in source view 0 (for point tracking).
  regions:       {name: (H, W) bool} extra scoring regions in the target (e.g.
                 "covisible", "disoccluded" on the synthetic benchmark).
  target_depth:  (H, W) exact target z-depth (synthetic data): regions also score depth AbsRel;
                 a predictor's `diagnostics(item)` hook sees it too, `predict` never.
  prediction_file: path of this item's image inside a predictions folder.
  """

  inputs: PredictorInput
  target_rgb: np.ndarray
  prediction_file: str
  target_seg: np.ndarray | None = None
  edit_labels: tuple[int, ...] = ()
  target_points: np.ndarray | None = None
  source_points: np.ndarray | None = None
  regions: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
  target_depth: np.ndarray | None = None
  meta: dict[str, Any] = dataclasses.field(default_factory=dict)

  @property
  def name(self) -> str:
    return self.inputs.name

  def request(self) -> PredictorInput:
    return self.inputs


def _check_image(x: np.ndarray, what: str, hw: tuple[int, int] | None) -> None:
  if not isinstance(x, np.ndarray) or x.ndim != 3 or x.shape[-1] != 3:
    raise ItemError(f"{what}: expected (H, W, 3), got {getattr(x, 'shape', type(x))}")
  if hw is not None and x.shape[:2] != hw:
    raise ItemError(f"{what}: resolution {x.shape[:2]} differs from the item's {hw}")
  if not np.all(np.isfinite(x)) or x.min() < 0 or x.max() > 1:
    raise ItemError(f"{what}: values must be finite and in [0, 1]")


def validate_item(item: EvalItem) -> EvalItem:
  """Check shapes, ranges and SE(3) of every field; raise ItemError naming the field."""
  inp, n = item.inputs, item.inputs.name
  if inp.source_rgb.ndim != 4 or inp.source_rgb.shape[-1] != 3:
    raise ItemError(f"item {n!r}, source_rgb: expected (V, H, W, 3), got {inp.source_rgb.shape}")
  V, H, W, _ = inp.source_rgb.shape
  for v in range(V):
    _check_image(inp.source_rgb[v], f"item {n!r}, source_rgb[{v}]", (H, W))
  _check_image(item.target_rgb, f"item {n!r}, target_rgb", (H, W))
  if inp.source_poses.shape != (V, 4, 4):
    raise ItemError(f"item {n!r}, source_poses: expected ({V}, 4, 4), got {inp.source_poses.shape}")
  check_se3(inp.source_poses, f"item {n!r}, source_poses")
  check_se3(inp.target_pose, f"item {n!r}, target_pose")
  K = np.asarray(inp.K)
  if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12:
    raise ItemError(f"item {n!r}, K: expected a finite invertible 3x3, got {K}")
  if inp.source_depth is not None and inp.source_depth.shape != (V, H, W):
    raise ItemError(f"item {n!r}, source_depth: expected ({V}, {H}, {W}), got {inp.source_depth.shape}")
  for field, arr in (("source_seg", inp.source_seg), ("target_seg", item.target_seg)):
    if arr is not None and (arr.shape != (H, W) or arr.dtype != np.int32):
      raise ItemError(f"item {n!r}, {field}: expected int32 ({H}, {W}), got {arr.dtype} {arr.shape}")
  if inp.motions is not None:
    for label, m in inp.motions.items():
      check_se3(m, f"item {n!r}, motions[{label}]")
  if inp.point_displacements is not None:
    pts = None if inp.points is None else np.asarray(inp.points)
    disp = np.asarray(inp.point_displacements)
    if pts is None or disp.shape != (len(pts), 3) or not np.all(np.isfinite(disp)):
      raise ItemError(f"item {n!r}, point_displacements: expected finite (N, 3) beside points (N, 2)")
  if item.target_depth is not None and item.target_depth.shape != (H, W):
    raise ItemError(f"item {n!r}, target_depth: expected ({H}, {W}), got {item.target_depth.shape}")
  for rname, mask in item.regions.items():
    if mask.shape != (H, W) or mask.dtype != np.bool_:
      raise ItemError(f"item {n!r}, region {rname!r}: expected bool ({H}, {W}), got {mask.dtype} {mask.shape}")
  return item


def validate_prediction(pred: Prediction, item: EvalItem) -> Prediction:
  """Check a prediction against its item; resolution mismatches are errors, never resized."""
  hw = item.target_rgb.shape[:2]
  if not isinstance(pred, Prediction):
    raise ItemError(f"item {item.name!r}: predictor returned {type(pred).__name__}, not Prediction")
  _check_image(pred.rgb, f"item {item.name!r}, prediction rgb", hw)
  for field in ("depth", "seg", "holes"):
    arr = getattr(pred, field)
    if arr is not None and arr.shape != hw:
      raise ItemError(f"item {item.name!r}, prediction {field}: expected {hw}, got {arr.shape}")
  return pred
