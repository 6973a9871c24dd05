"""The source's forward point splat on the target pixels Gamma's meshes miss although the source
sees them (the simulator's composite_fallback="splat"; p3sim_jax/simulator/composite.py).

Gamma triangulates the source depth map and drops the triangles across every depth edge, so
along silhouettes a target ray can slip between an object and what lies behind it: its first
hit is nothing, or the hidden space's undersurface with no observed surface behind. The forward
splat (geometry.forward_warp) carries each source pixel on its own, and lands there. Where
the first hit is hidden space, Gamma can show the observed surface behind it
(Conditioning.beyond); a splatted point in front of that surface is the nearer observed one.

    pixels, rgb, depth = splat_fallback(rgb, depth, K, pose, seg, target_pose, motions, cond, shown)
    pixels, rgb, depth = splat_fallback(..., shown, beyond=cond.beyond)   # also in front of what is behind hidden space
    pixels, rgb, depth = composite_fallback(rgb, depth, K, pose, seg, target_pose, motions, cond)  # the composite's rule
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from geometry.conditioning import HIT_SURFACE, HIT_UNKNOWN_SURFACE, BeyondHidden, Conditioning
from geometry.forward_warp import forward_warp


class SplatFallback(NamedTuple):
  """Where the splat stands in for Gamma's colour, and the splat itself (all (H, W) in the target)."""

  pixels: np.ndarray  # bool: the pixels the splat fills
  rgb: np.ndarray  # (H, W, 3) float32: the splat's colour (meaningful on `pixels`)
  depth: np.ndarray  # float32: the splatted point's depth (z in the target camera; 0 where none lands)


def splat_fallback(
  rgb: np.ndarray,
  depth: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  seg: np.ndarray | None,
  target_pose: np.ndarray,
  motions: dict | None,
  cond: Conditioning,
  shown: np.ndarray,
  beyond: BeyondHidden | None = None,
  z_tol: float = 0.03,
  min_weight: float = 0.3,
) -> SplatFallback:
  """SplatFallback (pixels, colour, depth): the splat of the source frame (rgb (H, W, 3),
  depth (H, W), K, pose world-from-camera, seg (H, W) labels or None) into target_pose, on
  the pixels off `shown` (H, W) bool where it lands and does not contradict Gamma's `cond`:

  - only source pixels of known motion are splatted (`motions` as Gamma's: None = a static
    scene, else {label: SE(3)}, absent labels unknown: their pixels are Psi's to place);
  - not where the first hit is an object of unknown motion;
  - where the first hit is an observed surface, only at its depth (within z_tol, relative), so
    that no splat shows through a surface Gamma resolves;
  - only where the splats' bilinear weight reaches min_weight (0.3: a pixel that only the faint
    tails of splats landing next to it reach is not one the source covers; chosen on a
    validation set, docs/results.md §2.3.3).

  With `beyond` (what lies behind hidden space) also the pixels of beyond.valid, shown or not,
  where the splat lies in front of that surface (nearer by more than z_tol).
  """
  depth = np.asarray(depth, np.float32)
  if motions is not None and seg is not None:
    depth = np.where(np.isin(seg, [int(k) for k in motions]), depth, 0.0).astype(np.float32)
  warp = forward_warp(
    np.asarray(rgb)[None],
    depth[None],
    K,
    np.asarray(pose)[None],
    target_pose,
    seg=seg,
    motions=motions,
    min_weight=min_weight,
  )
  gamma = np.asarray(cond.depth, np.float64)
  at_surface = np.abs(warp.depth - gamma) <= z_tol * np.maximum(gamma, 1e-6)
  agrees = (cond.hit_kind != HIT_SURFACE) | at_surface
  lands = ~warp.holes & (cond.hit_kind != HIT_UNKNOWN_SURFACE)
  pixels = ~np.asarray(shown, bool) & lands & agrees
  if beyond is not None:
    pixels |= beyond.valid & lands & (warp.depth < (1 - z_tol) * beyond.depth)
  return SplatFallback(pixels, warp.rgb, np.asarray(warp.depth, np.float32))


def composite_fallback(rgb, depth, K, pose, seg, target_pose, motions, cond: Conditioning) -> SplatFallback:
  """splat_fallback by the rule of the simulator's composite (composite_fallback="splat"): on every
  pixel Gamma does not colour itself (neither rgb_valid nor, with cond.beyond, the observed surface
  behind hidden space), and where the splat lies in front of that surface behind."""
  shown = np.asarray(cond.rgb_valid, bool) | (cond.beyond.valid if cond.beyond is not None else False)
  return splat_fallback(rgb, depth, K, pose, seg, target_pose, motions, cond, shown, cond.beyond)
