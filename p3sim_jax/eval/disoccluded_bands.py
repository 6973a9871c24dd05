"""Where a prediction loses on the disoccluded pixels: its squared error by the pixels' distance
to the nearest covisible pixel (experiments.bench.disoccluded_bands pools it per case;
docs/results.md §2.3.5). Next to what the source sees, the nearest observed colour is a strong
guess; deep inside a hole only a model of the world helps."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

BAND_EDGES = (0.0, 2.0, 4.0, 8.0, 16.0, np.inf)  # distance bands (lo, hi] in pixels


def band_index(covisible: np.ndarray, disoccluded: np.ndarray, edges=BAND_EDGES) -> np.ndarray:
  """(H, W) int: the band (0 .. len(edges) - 2) of each disoccluded pixel by its Euclidean
  distance to the nearest covisible pixel, -1 elsewhere. Without a covisible pixel every
  disoccluded pixel is in the last band."""
  covisible, disoccluded = np.asarray(covisible, bool), np.asarray(disoccluded, bool)
  if covisible.shape != disoccluded.shape or covisible.ndim != 2:
    raise ValueError(
      f"covisible and disoccluded must be matching (H, W) masks, got {covisible.shape}, {disoccluded.shape}"
    )
  if np.any(covisible & disoccluded):
    raise ValueError("a pixel cannot be covisible and disoccluded")
  edges = np.asarray(edges, np.float64)
  if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
    raise ValueError(f"edges must increase, got {edges}")
  dist = ndimage.distance_transform_edt(~covisible) if covisible.any() else np.full(covisible.shape, np.inf)
  band = np.searchsorted(edges, dist, side="left") - 1  # (lo, hi]: dist == hi is in the band below hi
  band = np.clip(band, 0, len(edges) - 2)
  return np.where(disoccluded, band, -1)


def band_errors(prediction: np.ndarray, target: np.ndarray, band: np.ndarray, n_bands: int) -> np.ndarray:
  """(n_bands, 2) float64: per band, the summed squared error of the (H, W, 3) prediction
  against the target in [0, 1] and the number of values (pixels x 3) it sums."""
  prediction, target = np.asarray(prediction, np.float64), np.asarray(target, np.float64)
  if prediction.shape != target.shape or prediction.shape[:2] != band.shape:
    raise ValueError(f"prediction {prediction.shape}, target {target.shape} and bands {band.shape} must match")
  err = ((prediction - target) ** 2).sum(-1)
  out = np.zeros((n_bands, 2))
  for b in range(n_bands):
    m = band == b
    out[b] = err[m].sum(), 3 * m.sum()
  return out
