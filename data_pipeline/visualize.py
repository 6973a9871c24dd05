"""Pictures of clips: colour-coded depth, flow (colour wheel), labels, and a contact sheet."""

from __future__ import annotations

import matplotlib
import numpy as np
from PIL import Image

from data_pipeline.clip_format import Clip


def colourise_depth(depth: np.ndarray) -> np.ndarray:
  """(H, W) z-depth -> (H, W, 3) float in [0, 1], inverse-depth colour map; no depth = black."""
  valid = np.isfinite(depth) & (depth > 0)
  disp = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
  if valid.any():
    lo, hi = np.percentile(disp[valid], [1, 99])
    disp = np.clip((disp - lo) / max(hi - lo, 1e-9), 0, 1)
  rgb = matplotlib.colormaps["magma"](disp)[..., :3]
  return np.where(valid[..., None], rgb, 0.0)


def colourise_flow(flow: np.ndarray, valid: np.ndarray | None = None, max_mag: float | None = None) -> np.ndarray:
  """(H, W, 2) flow -> colour wheel (hue = direction, saturation = magnitude); invalid = black."""
  dx, dy = flow[..., 0], flow[..., 1]
  mag = np.hypot(dx, dy)
  valid = np.ones(mag.shape, bool) if valid is None else valid
  max_mag = max_mag or max(float(np.percentile(mag[valid], 99)) if valid.any() else 1.0, 1e-6)
  hsv = np.stack([(np.arctan2(-dy, -dx) / np.pi + 1) / 2, np.clip(mag / max_mag, 0, 1), np.ones_like(mag)], axis=-1)
  rgb = matplotlib.colors.hsv_to_rgb(hsv)
  return np.where(valid[..., None], rgb, 0.0)


def colourise_labels(seg: np.ndarray) -> np.ndarray:
  palette = matplotlib.colormaps["tab10"](np.arange(10))[:, :3]
  rgb = palette[np.mod(seg, 10)]
  return np.where((seg == 0)[..., None], 0.15, rgb)


def clip_row(clip: Clip, t: int = 0) -> np.ndarray:
  """One row of panels: RGB t, RGB t+1, depth t, flow t->t+1, labels t."""
  panels = [clip.rgb[t], clip.rgb[min(t + 1, clip.num_frames - 1)]]
  h, w = clip.size
  blank = np.zeros((h, w, 3))
  panels.append(colourise_depth(clip.depth[t]) if clip.depth is not None else blank)
  panels.append(colourise_flow(clip.flow[t], clip.flow_valid[t]) if clip.flow is not None else blank)
  panels.append(colourise_labels(clip.seg[t]) if clip.seg is not None else blank)
  gap = np.ones((h, 2, 3))
  return np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)


def write_contact_sheet(clips: list[Clip], path: str) -> None:
  """PNG grid, one clip per row: RGB t, RGB t+1, depth, flow (colour wheel), labels."""
  rows = [clip_row(c) for c in clips]
  width = max(r.shape[1] for r in rows)
  rows = [np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0)), constant_values=1.0) for r in rows]
  sheet = np.concatenate(rows, axis=0)
  Image.fromarray(np.round(np.clip(sheet, 0, 1) * 255).astype(np.uint8)).save(path)
