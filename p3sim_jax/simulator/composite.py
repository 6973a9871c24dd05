"""The covisible composite readout (SimulatorConfig.composite="covisible"; beyond the paper).

Where Gamma renders the target pixel reliably (Conditioning.rgb_valid: its first hit is an
observed surface of known motion, coloured from the source), the output takes Gamma's
pixels; elsewhere (disoccluded space, objects of unknown motion, the frame's border) it keeps
what Psi drew. Psi's picture passes through the RGB codec, Gamma's does not, so pasting is
sharper where the geometry sees; what Psi adds is everything else. The seam is blended over
`blend` pixels inside the rendered region: the weight of Gamma's pixel rises linearly with
its distance to the nearest pixel Gamma does not render, from 0 at the edge to 1 at `blend`
pixels in, so a seam never shows a hard codec edge.

    weight = composite_weight(cond.rgb_valid, blend=2.0)    # (H, W) in [0, 1], 0 off rgb_valid
    rgb = composite(psi_rgb, cond.rgb, weight)               # (S, H, W, 3)
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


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


def composite(psi_rgb: np.ndarray, gamma_rgb: np.ndarray, weight: np.ndarray) -> np.ndarray:
  """(S, H, W, 3) Psi's frames, (H, W, 3) Gamma's render, (H, W) weight -> (S, H, W, 3)."""
  w = np.asarray(weight, np.float32)[None, ..., None]
  out = (1.0 - w) * np.asarray(psi_rgb, np.float32) + w * np.asarray(gamma_rgb, np.float32)[None]
  return np.clip(out, 0.0, 1.0).astype(np.float32)
