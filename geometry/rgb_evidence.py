"""Which of Gamma's rendered target pixels and patches are RGB evidence (the simulator's
rgb_sparse prompt, its covisible composite, and the token store's per-pair renders).

Gamma colours a target pixel only where its first hit is an observed surface of known motion
(Conditioning.rgb_valid). Along every silhouette that leaves a gap of a pixel or two: the
source depth map's triangles across the depth edge are dropped, and the target ray slips
between the object and what lies behind it onto the undersurface (hidden space). Those gap
pixels are covisible with the source almost always; left out, they cost every patch that an
outline crosses (on the synthetic benchmark 97% of the covisible pixels are coloured but
only 38% of them lie in fully coloured patches).

    ev = rgb_evidence(cond, patch=16, rule=EvidenceRule(gap_px=1))
    ev.image    (H, W, 3) Gamma's colours, each uncoloured pixel given its nearest coloured one's
    ev.pixels   (H, W) bool: rgb_valid with gaps narrower than 2 * gap_px + 1 pixels closed
    ev.patches  (H/p, W/p) bool: every pixel of the patch in `pixels` (and, with
                max_depth_jump, no depth step inside it: Conditioning.patch_valid's rule)

gap_px=0 and max_depth_jump=0.05 is Conditioning.patch_valid(p, "rgb") exactly. A closing
(dilate, then erode) fills only gaps narrower than its window: a large disoccluded region
keeps its size, so what Psi must fill stays Psi's.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from geometry.conditioning import Conditioning, _depth_jumps


@dataclasses.dataclass(frozen=True)
class EvidenceRule:
  gap_px: int = 1  # close gaps of rgb_valid up to 2 * gap_px pixels wide (0: none)
  max_depth_jump: float | None = None  # a patch with a larger relative depth step is no evidence (None: no test)

  def __post_init__(self):
    if int(self.gap_px) != self.gap_px or self.gap_px < 0:
      raise ValueError(f"gap_px must be an integer >= 0, got {self.gap_px!r}")
    if self.max_depth_jump is not None and not (np.isfinite(self.max_depth_jump) and self.max_depth_jump >= 0):
      raise ValueError(f"max_depth_jump must be None or a finite number >= 0, got {self.max_depth_jump!r}")

  def as_dict(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_fields(cls, gap_px, depth_jump) -> EvidenceRule:
    """From config fields: depth_jump 0 (or less) means no depth-step test."""
    return cls(int(gap_px), float(depth_jump) if depth_jump and float(depth_jump) > 0 else None)


@dataclasses.dataclass
class RgbEvidence:
  image: np.ndarray  # (H, W, 3) float32 in [0, 1]
  pixels: np.ndarray  # (H, W) bool
  patches: np.ndarray  # (H/p, W/p) bool


def nearest_fill(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
  """values at the nearest valid pixel, everywhere (valid pixels keep theirs)."""
  _, (rows, cols) = ndimage.distance_transform_edt(~valid, return_indices=True)
  return values[rows, cols]


def close_gaps(valid: np.ndarray, gap_px: int) -> np.ndarray:
  """valid with its gaps up to 2 * gap_px wide closed (a binary closing; gap_px 0: valid)."""
  if not gap_px:
    return valid
  g = int(gap_px)
  window = np.ones((2 * g + 1,) * 2, bool)
  # Edge-replicated padding: a gap that reaches the image border closes there too, and
  # the erosion's zero border does not shave the image edge.
  padded = np.pad(valid, 2 * g, mode="edge")
  return valid | ndimage.binary_closing(padded, structure=window)[2 * g : -2 * g, 2 * g : -2 * g]


def rgb_evidence(cond: Conditioning, patch: int, rule: EvidenceRule = EvidenceRule()) -> RgbEvidence:
  """The evidence of one conditioning under `rule` (module docstring)."""
  if cond.rgb is None or cond.rgb_valid is None:
    raise ValueError("rgb_evidence: the conditioning has no rgb (geometrize was called without rgb)")
  valid = np.asarray(cond.rgb_valid, bool)
  h, w = valid.shape
  if not isinstance(patch, (int, np.integer)) or patch <= 0 or h % patch or w % patch:
    raise ValueError(f"patch must be a positive integer dividing the image size {(h, w)}, got {patch!r}")
  if not valid.any():
    return RgbEvidence(np.zeros((h, w, 3), np.float32), valid, np.zeros((h // patch, w // patch), bool))
  pixels = close_gaps(valid, rule.gap_px)
  image = np.clip(nearest_fill(cond.rgb, valid), 0.0, 1.0).astype(np.float32)
  ok = pixels.reshape(h // patch, patch, w // patch, patch).all(axis=(1, 3))
  if rule.max_depth_jump is not None:
    depth = nearest_fill(cond.depth, cond.depth_valid) if cond.depth_valid.any() else cond.depth
    jumps = _depth_jumps(depth, patch, float(rule.max_depth_jump))
    ok &= ~jumps.reshape(h // patch, patch, w // patch, patch).any(axis=(1, 3))
  return RgbEvidence(image, pixels, ok)
