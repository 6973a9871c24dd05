"""Scores for partial-dynamics predictions: only the pixels of the objects whose motion was
*not* given (the undriven ones), where a model must infer what happened.

- region: every pixel an undriven object covers in the source or in the true target (where
  it was and where it really went); PSNR and depth AbsRel there, per sample.
- IoU per undriven object between where the prediction puts it (predicted target labels)
  and where it really went (true target labels); the mean over objects per sample.
- over S samples (multi-agent futures): best-of-S (the sample with the highest mean IoU),
  and the spread: per object, the standard deviation over samples of its predicted centroid
  (pixels), averaged over objects: how different the futures are.
"""

from __future__ import annotations

import numpy as np


def masked_psnr(pred, target, mask) -> float:
  """PSNR (peak 1) over the pixels of `mask`; NaN for an empty mask."""
  if not mask.any():
    return float("nan")
  mse = float(np.mean((pred[mask] - target[mask]) ** 2))
  return float(10 * np.log10(1.0 / max(mse, 1e-10)))


def _centroid(mask):
  rows, cols = np.nonzero(mask)
  return np.array([cols.mean(), rows.mean()]) if len(rows) else None


def undriven_region(source_seg, target_seg, undriven) -> np.ndarray:
  return np.isin(source_seg, list(undriven)) | np.isin(target_seg, list(undriven))


def undriven_scores(pred_rgb, pred_depth, pred_seg, target_rgb, target_depth, target_seg, source_seg, undriven) -> dict:
  """pred_*: (S, H, W[, 3]) samples; target_*: (H, W[, 3]) truth; undriven: labels. JSON-able dict."""
  pred_rgb, pred_depth = np.asarray(pred_rgb, np.float64), np.asarray(pred_depth, np.float64)
  if pred_rgb.ndim != 4 or pred_depth.shape != pred_rgb.shape[:3]:
    raise ValueError(f"pred_rgb (S, H, W, 3) and pred_depth (S, H, W), got {pred_rgb.shape}, {pred_depth.shape}")
  undriven = sorted(int(u) for u in undriven if int(u) != 0)
  region = undriven_region(source_seg, target_seg, undriven)
  samples = len(pred_rgb)
  depth_ok = region & (target_depth > 0)
  psnr = [masked_psnr(pred_rgb[s], target_rgb, region) for s in range(samples)]
  absrel = []
  for s in range(samples):
    m = depth_ok & (pred_depth[s] > 0)
    absrel.append(float(np.mean(np.abs(pred_depth[s][m] - target_depth[m]) / target_depth[m])) if m.any() else None)
  ious = np.full((samples, len(undriven)), np.nan)
  centroids: dict[int, list] = {u: [] for u in undriven}
  for s in range(samples):
    for k, u in enumerate(undriven):
      p, t = pred_seg[s] == u, target_seg == u
      union = (p | t).sum()
      if union:
        ious[s, k] = (p & t).sum() / union
      c = _centroid(p)
      if c is not None:
        centroids[u].append(c)
  mean_iou = np.nanmean(ious, axis=1) if len(undriven) else np.full(samples, np.nan)
  best = int(np.nanargmax(mean_iou)) if np.isfinite(mean_iou).any() else 0
  spreads = [float(np.linalg.norm(np.std(np.stack(c), axis=0))) for c in centroids.values() if len(c) >= 2]
  return {
    "undriven_labels": undriven,
    "region_pixels": int(region.sum()),
    "psnr": psnr,
    "depth_abs_rel": absrel,
    "iou": [None if not np.isfinite(v) else float(v) for v in mean_iou],
    "iou_per_label": {
      str(u): [None if not np.isfinite(v) else float(v) for v in ious[:, k]] for k, u in enumerate(undriven)
    },
    "best_of_samples": {
      "sample": best,
      "iou": None if not np.isfinite(mean_iou[best]) else float(mean_iou[best]),
      "psnr": psnr[best],
    },
    "centroid_spread_px": float(np.mean(spreads)) if spreads else None,
  }
