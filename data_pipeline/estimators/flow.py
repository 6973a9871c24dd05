"""Optical flow estimators: `estimator(rgb0, rgb1) -> (flow (H, W, 2) float32, valid (H, W) bool)`.

Flow follows the project's convention: (dx, dy) from frame 0 to frame 1, target = source +
flow. `valid` is where the estimate can be trusted: forward-backward consistent, landing
inside frame 1, and on texture (in a flat region any small flow fits the images).

- `DISFlow`: OpenCV's dense inverse search (built in; `opencv-python-headless`).
- `TorchFlow`: a RAFT-class network (RAFT, SEA-RAFT, DPFlow, a ptlflow model wrapped to this
  signature) saved as a `torch.export` program (`.pt2`, exported with dynamic batch and
  image size) or as TorchScript (other suffixes), loaded from a local file:
  `model(image0, image1)` with (B, 3, H, W) float images in `input_range` -> (B, 2, H, W)
  flow in pixels (or a list of refinements, the last taken). Images are padded to
  `pad_multiple`; validity is the forward-backward check. Needs the `estimators` extra.
- anything else: `module.path:factory`, a callable returning an estimator.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Protocol

import numpy as np


class FlowEstimator(Protocol):
  name: str

  def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def check_pair(rgb0: np.ndarray, rgb1: np.ndarray) -> None:
  for n, a in (("rgb0", rgb0), ("rgb1", rgb1)):
    if a.ndim != 3 or a.shape[-1] != 3:
      raise ValueError(f"{n} must be (H, W, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
      raise ValueError(f"{n} has non-finite values")
  if rgb0.shape != rgb1.shape:
    raise ValueError(f"rgb0 {rgb0.shape} and rgb1 {rgb1.shape} differ in shape")


def consistency(forward: np.ndarray, backward: np.ndarray, abs_px: float, rel: float) -> np.ndarray:
  """Forward-backward check: forward(x) + backward(x + forward(x)) ~ 0, landing inside the frame."""
  import cv2

  h, w = forward.shape[:2]
  cols, rows = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
  mx, my = cols + forward[..., 0], rows + forward[..., 1]
  back = cv2.remap(backward.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
  err = np.linalg.norm(forward + back, axis=-1)
  inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
  return inside & (err <= abs_px + rel * np.linalg.norm(forward, axis=-1))


def textured(gray: np.ndarray, threshold: float, window: int = 7) -> np.ndarray:
  """Pixels whose neighbourhood has gradient energy (grey in [0, 1]) above `threshold`."""
  import cv2

  gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
  gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
  energy = cv2.boxFilter(gx * gx + gy * gy, -1, (window, window))
  return np.sqrt(energy) > threshold


@dataclasses.dataclass
class DISFlow:
  """OpenCV DIS flow, both directions; valid = consistent & textured & inside."""

  preset: str = "medium"  # ultrafast | fast | medium
  fb_abs_px: float = 1.0
  fb_rel: float = 0.05
  min_texture: float = 0.005
  name: str = "dis"

  def __post_init__(self):
    import cv2

    presets = {
      "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
      "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
      "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }
    if self.preset not in presets:
      raise ValueError(f"DIS preset must be one of {sorted(presets)}, got {self.preset!r}")
    self._dis = cv2.DISOpticalFlow_create(presets[self.preset])
    self.name = f"dis:{self.preset}"

  def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    check_pair(rgb0, rgb1)
    g0, g1 = (cv2.cvtColor(np.round(np.clip(a, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY) for a in (rgb0, rgb1))
    fwd = self._dis.calc(g0, g1, None)
    bwd = self._dis.calc(g1, g0, None)
    valid = consistency(fwd, bwd, self.fb_abs_px, self.fb_rel) & textured(
      g0.astype(np.float32) / 255.0, self.min_texture
    )
    return np.where(valid[..., None], fwd, 0.0).astype(np.float32), valid


@dataclasses.dataclass
class TorchFlow:
  """A RAFT-class flow network from a local .pt2 (torch.export) or TorchScript file (no download)."""

  path: str
  input_range: str = "0-255"  # "0-255" (RAFT) | "0-1" | "-1-1"
  pad_multiple: int = 8
  device: str = "cpu"
  fb_abs_px: float = 1.0
  fb_rel: float = 0.05
  name: str = "torch_flow"

  def __post_init__(self):
    import os

    if not os.path.isfile(self.path):
      raise FileNotFoundError(f"no flow model file at {self.path!r} (nothing is downloaded)")
    if self.input_range not in ("0-255", "0-1", "-1-1"):
      raise ValueError(f"input_range must be '0-255', '0-1' or '-1-1', got {self.input_range!r}")
    try:
      import torch
    except ImportError as e:
      raise ImportError("TorchFlow needs torch: pip install -e '.[estimators]'") from e
    if self.path.endswith(".pt2"):
      self._model = torch.export.load(self.path).module().to(self.device)  # modes were fixed at export
    else:
      self._model = torch.jit.load(self.path, map_location=self.device).eval()
    self.name = f"torch_flow:{os.path.basename(self.path)}"

  def _flow(self, a, b):
    import torch

    with torch.no_grad():
      out = self._model(a, b)
    if isinstance(out, (list, tuple)):
      out = out[-1]
    return out

  def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import torch

    check_pair(rgb0, rgb1)
    h, w = rgb0.shape[:2]
    m = self.pad_multiple
    ph, pw = -h % m, -w % m
    scale, shift = {"0-255": (255.0, 0.0), "0-1": (1.0, 0.0), "-1-1": (2.0, -1.0)}[self.input_range]

    def tensor(x):
      x = np.pad(np.clip(x, 0, 1), ((0, ph), (0, pw), (0, 0)), mode="edge") * scale + shift
      return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32)).to(self.device)

    a, b = tensor(rgb0), tensor(rgb1)
    both = self._flow(torch.cat([a, b]), torch.cat([b, a]))  # forward and backward in one call
    if tuple(both.shape) != (2, 2, h + ph, w + pw):
      raise ValueError(f"{self.path}: model returned shape {tuple(both.shape)}, expected (2, 2, {h + ph}, {w + pw})")
    f = both.float().cpu().numpy()[:, :, :h, :w].transpose(0, 2, 3, 1)
    valid = consistency(f[0], f[1], self.fb_abs_px, self.fb_rel) & np.all(np.isfinite(f[0]), -1)
    return np.where(valid[..., None], f[0], 0.0).astype(np.float32), valid


def resolve_factory(spec: str):
  """'package.module:factory' -> the callable (the same spelling as --predictor)."""
  mod, _, attr = spec.partition(":")
  try:
    return getattr(importlib.import_module(mod), attr)
  except (ImportError, AttributeError) as e:
    raise ValueError(f"cannot load {spec!r}: {e}") from e


def make_flow_estimator(spec: str) -> FlowEstimator | None:
  """'' or 'none' -> None; 'dis' / 'dis:PRESET'; 'torch:MODEL.pt'; 'module:factory' (called with no argument)."""
  if spec in ("", "none"):
    return None
  kind, _, arg = spec.partition(":")
  if kind == "dis":
    return DISFlow(preset=arg or "medium")
  if kind == "torch" and arg:
    return TorchFlow(arg)
  if "." in kind and arg:
    return resolve_factory(spec)()
  raise ValueError(
    f"unknown flow estimator {spec!r} (known: 'dis', 'dis:PRESET', 'torch:MODEL.pt', 'module.path:factory', 'none')"
  )
