"""Monocular depth estimators: `estimator(rgb (T, H, W, 3) in [0, 1]) -> z-depth (T, H, W) float32`.

The depth is in the estimator's own unit (`kind`: "metric" or "relative"); 0 = no
measurement. `scale_alignment` ties it to a clip's poses, `depth_normalization` to the
codec's disparity.

- `DepthAnything`: Depth Anything V2 through `transformers` (`AutoModelForDepthEstimation`)
  from a local directory holding `config.json`, the weights and `preprocessor_config.json`
  (what `save_pretrained` writes; no download: `local_files_only`). A metric model
  (`depth_estimation_type="metric"`) predicts z-depth in metres; a relative one predicts
  affine-invariant disparity, read here as z = 1 / disparity up to scale.
- anything else: `module.path:factory`, a callable returning an estimator.

Needs the `estimators` extra (torch, transformers).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Protocol

import numpy as np

from data_pipeline.estimators.depth_normalization import depth_from_disparity


class DepthEstimator(Protocol):
  name: str
  kind: str  # "metric" | "relative"

  def __call__(self, rgb: np.ndarray) -> np.ndarray: ...


def check_frames(rgb: np.ndarray) -> np.ndarray:
  rgb = np.asarray(rgb)
  if rgb.ndim != 4 or rgb.shape[-1] != 3:
    raise ValueError(f"rgb must be (T, H, W, 3), got {rgb.shape}")
  if not np.issubdtype(rgb.dtype, np.floating) or not np.all(np.isfinite(rgb)) or rgb.min() < 0 or rgb.max() > 1:
    raise ValueError("rgb must be finite floats in [0, 1]")
  return rgb.astype(np.float32)


@dataclasses.dataclass
class DepthAnything:
  path: str
  batch: int = 4
  device: str = "cpu"
  name: str = "depth_anything"
  kind: str = ""

  def __post_init__(self):
    if not os.path.isfile(os.path.join(self.path, "config.json")):
      raise FileNotFoundError(
        f"no Depth Anything model at {self.path!r} (expected config.json, weights and preprocessor_config.json "
        "as written by save_pretrained; nothing is downloaded)"
      )
    try:
      import torch  # noqa: F401
      from transformers import AutoImageProcessor, AutoModelForDepthEstimation
    except ImportError as e:
      raise ImportError("Depth Anything needs torch and transformers: pip install -e '.[estimators]'") from e
    self._processor = AutoImageProcessor.from_pretrained(self.path, local_files_only=True)
    self._model = AutoModelForDepthEstimation.from_pretrained(self.path, local_files_only=True).to(self.device).eval()
    self.kind = "metric" if getattr(self._model.config, "depth_estimation_type", "relative") == "metric" else "relative"
    self.name = f"depth_anything:{os.path.basename(os.path.normpath(self.path))}"

  def __call__(self, rgb: np.ndarray) -> np.ndarray:
    import torch

    rgb = check_frames(rgb)
    h, w = rgb.shape[1:3]
    out = []
    for i in range(0, len(rgb), self.batch):
      chunk = list(rgb[i : i + self.batch])
      inputs = self._processor(images=chunk, return_tensors="pt", do_rescale=False).to(self.device)
      with torch.no_grad():
        pred = self._model(**inputs)
      post = self._processor.post_process_depth_estimation(pred, target_sizes=[(h, w)] * len(chunk))
      out.extend(p["predicted_depth"].float().cpu().numpy() for p in post)
    y = np.stack(out).astype(np.float32)
    if self.kind == "metric":
      return np.where(np.isfinite(y) & (y > 0), y, 0.0).astype(np.float32)
    return depth_from_disparity(y)


def make_depth_estimator(spec: str) -> DepthEstimator | None:
  """'' / 'none' -> None; 'depth_anything:/local/dir'; 'module.path:factory'."""
  if spec in ("", "none"):
    return None
  kind, _, arg = spec.partition(":")
  if kind == "depth_anything" and arg:
    return DepthAnything(arg)
  if "." in kind and arg:
    from data_pipeline.estimators.flow import resolve_factory

    return resolve_factory(spec)()
  raise ValueError(f"unknown depth estimator {spec!r} (known: 'depth_anything:DIR', 'module.path:factory', 'none')")
