"""Score one prediction against its item: whole-image metrics, per-region metrics, edit
adherence. Host-side wrapper around the jitted metric functions."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from p3sim_jax.eval import image_metrics
from p3sim_jax.eval.edit_adherence import GroundTruthMasks, MaskSource, edit_adherence
from p3sim_jax.eval.items import EvalItem, Prediction
from p3sim_jax.eval.lpips import LPIPS

# PSNR of identical images is +inf; like 3DEditBench's harness we cap it so means stay finite.
PSNR_CAP = 100.0

_psnr = jax.jit(image_metrics.psnr)
_ssim = jax.jit(image_metrics.ssim)


def _f(x) -> float:
  x = float(x)
  return x if math.isnan(x) else min(x, PSNR_CAP)


class Scorer:
  """Callable: (item, prediction) -> {metric: float}; NaN where a metric is undefined."""

  def __init__(self, lpips: LPIPS | None = None, mask_source: MaskSource | None = None):
    self.lpips = lpips or LPIPS()
    self.mask_source = mask_source or GroundTruthMasks()

  def __call__(self, item: EvalItem, pred: Prediction) -> dict[str, float]:
    image_metrics.check_image_pair(pred.rgb, item.target_rgb, f"item {item.name!r}")
    p, t = jnp.asarray(pred.rgb, jnp.float32), jnp.asarray(item.target_rgb, jnp.float32)
    out = {"psnr": _f(_psnr(p, t)), "ssim": float(_ssim(p, t)), "lpips": float(self.lpips(pred.rgb, item.target_rgb))}
    if item.edit_labels:
      out["edit_adherence"] = edit_adherence(item, pred, self.mask_source)
    if pred.holes is not None:
      out["hole_fraction"] = float(np.mean(pred.holes))
    for region, mask in sorted(item.regions.items()):
      m = jnp.asarray(mask)
      out[f"{region}_fraction"] = float(np.mean(mask))
      out[f"{region}_psnr"] = _f(_psnr(p, t, m))
      out[f"{region}_ssim"] = float(_ssim(p, t, m))
      out[f"{region}_lpips"] = float(self.lpips(pred.rgb, item.target_rgb, mask=mask))
      if pred.depth is not None and item.target_depth is not None:
        out[f"{region}_depth_abs_rel"] = depth_abs_rel(pred.depth, item.target_depth, mask)
    return out


def depth_abs_rel(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> float:
  """Mean |pred - target| / target over mask pixels where both have depth; NaN if none."""
  m = np.asarray(mask, bool) & (target > 0) & (pred > 0) & np.isfinite(pred)
  return float(np.mean(np.abs(pred[m] - target[m]) / target[m])) if m.any() else float("nan")
