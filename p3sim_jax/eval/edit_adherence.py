"""Edit Adherence (3DEditBench): IoU between the edited object's mask in the prediction and
in the ground-truth target, with a pluggable source for both masks.

3DEditBench obtains both masks with SAM from point prompts (the target's annotated object
points; in the prediction, the source points carried along by optical flow). SAM weights
cannot be downloaded here, so where the masks come from is a `MaskSource`:

- `GroundTruthMasks`: exact target labels (synthetic data) for the target, and the
  predictor's own predicted labels (`Prediction.seg`) for the prediction.
- `SamMasks`: a local SAM checkpoint (the `segment_anything` package), prompted with the
  item's points like the benchmark; prediction prompts come from `Prediction.seg`-free
  point tracking supplied by the caller (default: the target points, see its docstring).

A source returns None when it cannot produce a mask; the item's edit adherence is then
NaN and is excluded (and counted) in the aggregate, never silently zero.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from p3sim_jax.eval.items import EvalItem, Prediction


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
  """|a & b| / |a | b| for boolean masks; 1.0 when both are empty (the benchmark's rule)."""
  a, b = np.asarray(a, bool), np.asarray(b, bool)
  if a.shape != b.shape:
    raise ValueError(f"mask_iou: shapes differ, {a.shape} vs {b.shape}")
  union = np.logical_or(a, b).sum()
  return float(np.logical_and(a, b).sum() / union) if union else 1.0


class MaskSource(Protocol):
  """Masks of edited object `label` in the target image and in the prediction."""

  name: str

  def target_mask(self, item: EvalItem, label: int) -> np.ndarray | None: ...

  def prediction_mask(self, item: EvalItem, pred: Prediction, label: int) -> np.ndarray | None: ...


class GroundTruthMasks:
  """Target: `item.target_seg == label`. Prediction: `pred.seg == label` (the predictor's
  own masks, e.g. the simulator's or a warping baseline's)."""

  name = "gt"

  def target_mask(self, item, label):
    return None if item.target_seg is None else item.target_seg == label

  def prediction_mask(self, item, pred, label):
    return None if pred.seg is None else pred.seg == label


class SamMasks:
  """SAM with point prompts, as 3DEditBench computes masks.

  `predictor_factory` builds an object with SAM's `SamPredictor` API (`set_image(uint8
  HxWx3)`, `predict(point_coords, point_labels, multimask_output=True) -> masks, scores,
  logits`); by default a local checkpoint loaded via `segment_anything`. The best-scoring
  of the multimask outputs is used. Prompts in the prediction come from `track_points(item,
  pred) -> (N, 2)`; 3DEditBench moves the source points with optical flow from the source
  to the prediction. Without a flow model, the default uses the ground-truth target points,
  which asks "is the object where it should be, and is it the right shape there".
  """

  name = "sam"

  def __init__(
    self,
    checkpoint: str | None = None,
    model_type: str = "vit_h",
    predictor_factory: Callable[[], object] | None = None,
    track_points: Callable[[EvalItem, Prediction], np.ndarray] | None = None,
  ):
    if predictor_factory is None:
      if not checkpoint:
        raise ValueError("SamMasks: pass checkpoint= (a local SAM .pth) or predictor_factory=")
      predictor_factory = lambda: _load_sam(checkpoint, model_type)  # noqa: E731
    self._factory = predictor_factory
    self._sam = None
    self._track = track_points or (lambda item, pred: item.target_points)

  def _segment(self, rgb: np.ndarray, points: np.ndarray | None) -> np.ndarray | None:
    if points is None or len(points) == 0:
      return None
    if self._sam is None:
      self._sam = self._factory()
    from p3sim_jax.eval.image_io import to_uint8

    self._sam.set_image(to_uint8(rgb))
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    masks, scores, _ = self._sam.predict(point_coords=pts, point_labels=np.ones(len(pts), int), multimask_output=True)
    return np.asarray(masks[int(np.argmax(scores))], bool)

  def target_mask(self, item, label):
    return self._segment(item.target_rgb, item.target_points)

  def prediction_mask(self, item, pred, label):
    return self._segment(pred.rgb, self._track(item, pred))


def _load_sam(checkpoint: str, model_type: str):
  try:
    from segment_anything import SamPredictor, sam_model_registry
  except ImportError as e:
    raise ImportError(
      "SamMasks needs the `segment_anything` package (and torch) and a local checkpoint; or use mask source 'gt'"
    ) from e
  return SamPredictor(sam_model_registry[model_type](checkpoint=checkpoint).eval())


def edit_adherence(item: EvalItem, pred: Prediction, source: MaskSource) -> float:
  """Mean IoU over the item's edited objects; NaN when it has none or a mask is unavailable."""
  ious = []
  for label in item.edit_labels:
    t, p = source.target_mask(item, label), source.prediction_mask(item, pred, label)
    if t is None or p is None:
      return float("nan")
    ious.append(mask_iou(p, t))
  return float(np.mean(ious)) if ious else float("nan")


def make_mask_source(spec: str, **kwargs) -> MaskSource:
  """'gt' | 'sam:/path/to/sam.pth' (optionally 'sam:vit_b:/path')."""
  if spec == "gt":
    return GroundTruthMasks()
  if spec.startswith("sam:"):
    rest = spec[4:]
    model_type, _, ckpt = (
      rest.partition(":") if rest.split(":")[0] in ("vit_h", "vit_l", "vit_b") else ("vit_h", "", rest)
    )
    return SamMasks(checkpoint=ckpt, model_type=model_type, **kwargs)
  raise ValueError(f"unknown mask source {spec!r}: use 'gt' or 'sam:/path/to/checkpoint.pth'")
