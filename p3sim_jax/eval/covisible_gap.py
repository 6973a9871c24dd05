"""Where p3sim's covisible PSNR loses to the forward warp, per benchmark item
(experiments.bench.covisible_gap prints the pooled table; docs/results.md §2.3.1)."""

from __future__ import annotations

import numpy as np

KINDS = ("nothing", "surface", "unknown_surface", "undersurface", "behind_surface")  # HIT_* order


def pooled_psnr(sse: float, n: int) -> float:
  """PSNR (peak 1) of a summed squared error over n values; NaN without values, inf without error."""
  if not n:
    return float("nan")
  return float(10 * np.log10(n / sse)) if sse > 0 else float("inf")


def item_figures(item, prediction: np.ndarray | None) -> dict:
  """Sums of squared error and counts for one synthetic-benchmark item of known motion (pooled
  over a case by the caller; pooled_psnr). Keys: gamma_both / warp_both (Gamma's and the warp's
  colour where both colour a covisible pixel), warp_rest (the warp on the covisible pixels the
  composite leaves), covisible_px, rest_px, rest_<kind>_px (by Gamma's first hit); with a
  prediction also pred_<region> / splat_<region> (region all, covisible, disoccluded: as is,
  and with the composite's point-splat fallback, geometry.splat_fallback.composite_fallback, pasted on it), fallback_px, pixels."""
  from geometry import EvidenceRule, geometrize, rgb_evidence
  from geometry.forward_warp import forward_warp
  from geometry.splat_fallback import composite_fallback

  i, target = item.inputs, item.target_rgb
  cond = geometrize(
    i.source_depth[0],
    i.K,
    i.source_poses[0],
    i.target_pose,
    i.source_seg,
    i.motions,
    rgb=i.source_rgb[0],
    beyond_hidden=True,
  )
  shown = rgb_evidence(cond, 16, EvidenceRule()).pixels | cond.beyond.valid
  warp = forward_warp(
    i.source_rgb, i.source_depth, i.K, i.source_poses, i.target_pose, seg=i.source_seg, motions=i.motions, fill="none"
  )
  cov = item.regions["covisible"]
  err = lambda img, m: (float(np.sum((img[m] - target[m]) ** 2)), int(m.sum()) * 3)
  both = cov & cond.rgb_valid & ~warp.holes
  rest = cov & ~shown
  out = {
    "gamma_both": err(cond.rgb, both),
    "warp_both": err(warp.rgb, both),
    "warp_rest": err(warp.rgb, rest & ~warp.holes),
  }
  out["covisible_px"], out["rest_px"] = int(cov.sum()), int(rest.sum())
  for k, name in enumerate(KINDS):
    out[f"rest_{name}_px"] = int((rest & (cond.hit_kind == k)).sum())
  if prediction is not None:
    fallback, splat, _ = composite_fallback(
      i.source_rgb[0], i.source_depth[0], i.K, i.source_poses[0], i.source_seg, i.target_pose, i.motions, cond
    )
    splat = np.where(fallback[..., None], splat, prediction)
    every = np.ones(cov.shape, bool)
    for region, m in (("all", every), ("covisible", cov), ("disoccluded", item.regions["disoccluded"])):
      out[f"pred_{region}"], out[f"splat_{region}"] = err(prediction, m), err(splat, m)
    out["fallback_px"], out["pixels"] = int(fallback.sum()), int(every.sum())
  return out
