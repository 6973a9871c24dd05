"""The composite readouts (SimulatorConfig.composite="covisible" | "observed"; beyond the paper).

Where Gamma renders the target pixel reliably (Conditioning.rgb_valid: its first hit is an
observed surface of known motion, coloured from the source), the output takes Gamma's
pixels; elsewhere (disoccluded space, objects of unknown motion, the frame's border) it keeps
what Psi drew. Psi's picture passes through the RGB codec, Gamma's does not, so pasting is
sharper where the geometry sees; what Psi adds is everything else. The seam is blended over
`blend` pixels so that it never shows a hard codec edge, on one of two sides (`seam`):
- "inside": the weight of Gamma's pixel rises linearly with its distance to the nearest
  pixel Gamma does not render, from 0 at the edge to 1 at `blend` pixels in: the band mixes
  Gamma's exact pixels with Psi's codec-blurred ones;
- "outside": Gamma's pixels are kept as rendered, and the `blend` pixels outside its region
  take a falling share of the nearest rendered colour: the band mixes Psi's guess with its
  observed neighbour, and no observed pixel is degraded.

    weight = composite_weight(cond.rgb_valid, blend=2.0)    # (H, W) in [0, 1], 0 off rgb_valid
    rgb = composite(psi_rgb, cond.rgb, weight)               # (S, H, W, 3): the inside seam
    rgb = seam_composite(psi_rgb, cond.rgb, cond.rgb_valid, 2.0, "outside")  # or the outside one

With `composite_fallback="splat"` the pasted region also takes, on the covisible pixels
Gamma's meshes leave uncoloured, the source's forward point splat (with_splat_fallback,
geometry.splat_fallback).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from geometry.conditioning import BeyondHidden, Conditioning
from geometry.forward_warp import flow_warp
from geometry.rgb_evidence import close_gaps, nearest_fill
from geometry.splat_fallback import composite_fallback
from p3sim_jax.simulator.config import SEAMS


def composite_weight(rgb_valid: np.ndarray, blend: float = 2.0) -> np.ndarray:
  """(H, W) float32 weight of Gamma's pixel: 0 where rgb_valid is False, ramping to 1 at
  `blend` pixels from the nearest invalid pixel (blend 0: the mask itself)."""
  valid = np.asarray(rgb_valid, bool)
  if valid.ndim != 2:
    raise ValueError(f"rgb_valid must be an (H, W) mask, got shape {valid.shape}")
  if blend <= 0 or not valid.any():
    return valid.astype(np.float32)
  if valid.all():
    return np.ones(valid.shape, np.float32)
  # Distance (pixels) from each valid pixel to the nearest invalid one: 1 next to the edge.
  dist = ndimage.distance_transform_edt(valid)
  return np.where(valid, np.clip(dist / (float(blend) + 1.0), 0.0, 1.0), 0.0).astype(np.float32)


def outside_weight(valid: np.ndarray, blend: float) -> np.ndarray:
  """(H, W) float32 weight of the nearest rendered colour for seam="outside": 1 on `valid`,
  falling linearly to 0 at `blend` + 1 pixels outside it (blend 0: the mask itself)."""
  valid = np.asarray(valid, bool)
  if valid.ndim != 2:
    raise ValueError(f"valid must be an (H, W) mask, got shape {valid.shape}")
  if blend <= 0 or not valid.any() or valid.all():
    return valid.astype(np.float32)
  dist = ndimage.distance_transform_edt(~valid)  # 0 on valid, 1 next to it
  return np.clip(1.0 - dist / (float(blend) + 1.0), 0.0, 1.0).astype(np.float32)


def seam_composite(
  psi_rgb: np.ndarray,
  image: np.ndarray,
  valid: np.ndarray,
  blend: float,
  seam: str = "inside",
  protect: np.ndarray | None = None,
) -> np.ndarray:
  """(S, H, W, 3) Psi's frames with `image` pasted on `valid`, the seam blended on `seam`'s
  side of the mask's edge (module docstring). `protect` (H, W) bool: pixels off `valid`
  that an outside seam leaves as they are (an earlier paste's observed pixels)."""
  if seam == "inside":
    return composite(psi_rgb, image, composite_weight(valid, blend))
  if seam != "outside":
    raise ValueError(f"seam must be one of {SEAMS}, got {seam!r}")
  valid = np.asarray(valid, bool)
  if not valid.any():
    return composite(psi_rgb, image, np.zeros(valid.shape, np.float32))
  weight = outside_weight(valid, blend)
  if protect is not None:
    weight = np.where(np.asarray(protect, bool) & ~valid, 0.0, weight).astype(np.float32)
  return composite(psi_rgb, nearest_fill(np.asarray(image, np.float32), valid), weight)


def covisible_composite(
  psi_rgb: np.ndarray,
  psi_depth: np.ndarray,
  gamma_rgb: np.ndarray,
  gamma_pixels: np.ndarray,
  beyond: BeyondHidden | None,
  blend: float,
  gate_tol: float = 0.0,
  seam: str = "inside",
) -> np.ndarray:
  """The composite of S samples (SimulatorConfig.composite): Gamma's render on gamma_pixels;
  with `beyond` ("observed") also, where Gamma's first hit is hidden space, the observed
  surface behind it: everywhere (gate_tol 0), or (gate_tol > 0) in each sample whose own
  predicted depth there is within gate_tol of that surface's, since the hidden volume is only
  where something *might* stand and Psi's depth says whether it does. Psi's pixels elsewhere.

  psi_rgb (S, H, W, 3), psi_depth (S, H, W), gamma_rgb (H, W, 3), gamma_pixels (H, W) bool."""
  if beyond is None:
    return seam_composite(psi_rgb, gamma_rgb, gamma_pixels, blend, seam)
  out = np.empty(np.shape(psi_rgb), np.float32)
  for s, depth in enumerate(np.asarray(psi_depth)):
    shows = beyond_shown(depth, beyond, gate_tol, gamma_pixels)
    image = np.where(shows[..., None], beyond.rgb, gamma_rgb)
    out[s] = seam_composite(psi_rgb[s][None], image, gamma_pixels | shows, blend, seam)[0]
  return out


def beyond_shown(psi_depth: np.ndarray, beyond: BeyondHidden, gate_tol: float, gamma_pixels: np.ndarray) -> np.ndarray:
  """(H, W) bool: where covisible_composite shows the observed surface behind hidden space in a
  sample of this predicted depth (off the pixels Gamma's render already gives)."""
  return (hidden_gate(psi_depth, beyond, gate_tol) if gate_tol > 0 else beyond.valid) & ~np.asarray(gamma_pixels, bool)


def composited_surface(
  psi_depth: np.ndarray,
  gamma_pixels: np.ndarray,
  gamma_depth: np.ndarray,
  beyond: BeyondHidden | None,
  gate_tol: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
  """What covisible_composite takes from the geometry in each of S samples, and how far away it
  is: (S, H, W) bool pixels and (S, H, W) float64 depth (0 = unknown). gamma_pixels (H, W) and
  gamma_depth (H, W): the pasted render and its surface's depth (with_splat_fallback's); with
  `beyond`, also the surface behind hidden space where the composite shows it, at its depth.
  carry_unknown tests carried pixels against this depth: a known surface the composite shows is
  in front of a carried one or not, whichever of Gamma's sources shows it."""
  psi_depth = np.asarray(psi_depth)
  n = len(psi_depth)
  pixels = np.repeat(np.asarray(gamma_pixels, bool)[None], n, axis=0)
  depth = np.repeat(np.asarray(gamma_depth, np.float64)[None], n, axis=0)
  if beyond is not None:
    for s, d in enumerate(psi_depth):
      shows = beyond_shown(d, beyond, gate_tol, gamma_pixels)
      pixels[s] |= shows
      depth[s] = np.where(shows, beyond.depth, depth[s])
  return pixels, depth


def with_splat_fallback(
  image: np.ndarray, pixels: np.ndarray, cond: Conditioning, source, target_pose, motions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Gamma's composited (image, pixels) with the source Frame's point splat
  (geometry.splat_fallback.composite_fallback) wherever Gamma itself colours no pixel (not rgb_valid), the splat lands and agrees with Gamma:
  on pixels the composite would leave to Psi although the source sees them, and on the
  silhouette gaps the evidence rule closes (`pixels` off rgb_valid), whose nearest colour is
  often the far side of the edge. Of the pixels behind hidden space that composite="observed"
  shows, those where the splat lies in front of the surface behind. Returns (image, pixels,
  depth): depth is the shown surface's, the splat's where it fills and Gamma's elsewhere."""
  extra, splat, splat_depth = composite_fallback(
    source.rgb, source.depth, source.K, source.pose, source.seg, target_pose, motions, cond
  )
  image = np.where(extra[..., None], splat, image).astype(np.float32)
  depth = np.where(extra, splat_depth, cond.depth).astype(np.float32)
  return image, np.asarray(pixels, bool) | extra, depth


def hidden_gate(psi_depth: np.ndarray, beyond: BeyondHidden, tol: float) -> np.ndarray:
  """(H, W) bool: the pixels behind hidden space whose predicted depth is that of the
  observed surface behind it, within a relative tolerance."""
  d = beyond.depth.astype(np.float64)
  return beyond.valid & (np.abs(np.asarray(psi_depth, np.float64) - d) <= tol * d)


def composite(psi_rgb: np.ndarray, gamma_rgb: np.ndarray, weight: np.ndarray) -> np.ndarray:
  """(S, H, W, 3) Psi's frames, (H, W, 3) Gamma's render, (H, W) weight -> (S, H, W, 3)."""
  w = np.asarray(weight, np.float32)[None, ..., None]
  out = (1.0 - w) * np.asarray(psi_rgb, np.float32) + w * np.asarray(gamma_rgb, np.float32)[None]
  return np.clip(out, 0.0, 1.0).astype(np.float32)


def carry_unknown(
  psi_rgb: np.ndarray,
  source_rgb: np.ndarray,
  source_depth: np.ndarray,
  flows: np.ndarray,
  unknown: np.ndarray,
  gamma_depth: np.ndarray,
  gamma_pixels: np.ndarray,
  blend: float = 1.0,
  gap_px: int = 1,
  z_tol: float = 0.03,
  seam: str = "inside",
) -> np.ndarray:
  """Partial dynamics' carried composite (SimulatorConfig.carry_unknown; beyond the paper).

  Psi samples the flow of every pixel whose motion the user did not give: that flow is its
  prediction of where those objects go. Each sample's source pixels of unknown motion are
  carried along its own flow (geometry.forward_warp.flow_warp) and replace Psi's decoded
  pixels where they land, unless Gamma renders a nearer surface of known motion there
  (its depth is exact; the carried pixel's is its source depth). Cracks between carried
  pixels up to 2 * gap_px wide (neighbouring patches' flows part) take the nearest carried
  colour, as Gamma's render does (geometry.rgb_evidence). The seam is blended over `blend`
  pixels on `seam`'s side of the carried region's edge, as the covisible composite's.

  psi_rgb (S, H, W, 3), source_rgb (H, W, 3), source_depth (H, W), flows (S, H, W, 2),
  unknown (H, W) bool, gamma_depth (H, W) or (S, H, W) (0 = none), gamma_pixels (H, W) or
  (S, H, W) bool: the pixels the composite took from the geometry and the depth of the surface
  it shows there (composited_surface: Gamma's render, the splat, the surface behind hidden
  space). Returns (S, H, W, 3).
  """
  out = np.array(psi_rgb, np.float32, copy=True)
  shape = out.shape[:3]
  gamma_depth = np.broadcast_to(np.asarray(gamma_depth, np.float64), shape)
  gamma_pixels = np.broadcast_to(np.asarray(gamma_pixels, bool), shape)
  for s, flow in enumerate(np.asarray(flows)):
    w = flow_warp(source_rgb, source_depth, flow, select=unknown)
    landed = ~w.holes
    if not landed.any():
      continue
    carried = close_gaps(landed, gap_px)
    rgb, depth = nearest_fill(w.rgb, landed), nearest_fill(w.depth, landed)
    shown, shown_depth = gamma_pixels[s], gamma_depth[s]
    gamma_behind = ~shown | (shown_depth <= 0) | (depth < shown_depth * (1 - z_tol))
    paste = carried & gamma_behind
    out[s] = seam_composite(out[s][None], rgb, paste, blend, seam, protect=shown)[0]
  return out
