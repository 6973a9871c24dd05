"""Undersurfaces of one depth map, from frustum-aligned occupancy volumes.

A world-aligned voxel grid makes the source frustum a staircase (docs/design.md §5). Here
the volume is aligned with the camera instead: one column of nodes per pixel ray, so the
carved free space {z < D(u) + epsilon} is represented exactly. The field sampled at the
nodes is the signed distance along the ray to the carving depth, linear in z, so marching
cubes puts the undersurface exactly at D(u) + epsilon on every ray, with walls between a
valid ray and an invalid one (or the image border) hugging the valid ray.

Two kinds of volume:
  * the background's: all space the source camera did not observe (behind D + epsilon, at
    invalid pixels, outside the frustum);
  * an object's: only the slab behind its own pixels, from D + epsilon to D + epsilon +
    extent (its plausible depth), so that moving the object does not drag the whole scene's
    hidden volume along (docs/design.md §5).
"""

from __future__ import annotations

import numpy as np

from geometry.camera import transform_points
from geometry.isosurface import free_space_boundary

_BIG = np.float32(1e6)  # "infinitely" free / hidden: walls hug the finite side


def _padded_rays(rows: slice, cols: slice, K: np.ndarray) -> np.ndarray:
  """(R+2, C+2, 3) camera rays (z = 1) of a pixel window plus a one-pixel border."""
  r = np.arange(rows.start - 1, rows.stop + 1, dtype=np.float64)
  c = np.arange(cols.start - 1, cols.stop + 1, dtype=np.float64)
  cc, rr = np.meshgrid(c, r)
  return np.stack([(cc - K[0, 2]) / K[0, 0], (rr - K[1, 2]) / K[1, 1], np.ones_like(cc)], -1)


def _nodes(rays: np.ndarray, z: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """(R, C, L, 3) world positions of nodes at per-node z-depth `z` (R, C, L) along rays."""
  return transform_points(pose, rays[:, :, None, :] * z[..., None])


def _pad(a: np.ndarray, value) -> np.ndarray:
  return np.pad(a, 1, constant_values=value)


def background_undersurface(
  depth: np.ndarray, valid: np.ndarray, K: np.ndarray, pose: np.ndarray, epsilon: float
) -> tuple[np.ndarray, np.ndarray]:
  """Boundary of everything the camera did not observe, front faces towards free space."""
  if not np.any(valid):
    return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
  h, w = depth.shape
  carve = np.where(valid, depth.astype(np.float64) + epsilon, np.nan)
  z_near = 1e-2 * float(np.nanmin(carve))  # the apex: space this close is observed
  z_far = 1.5 * float(np.nanmax(carve))
  layers = np.array([0.0, z_near, z_far])  # layer 0 is padding (hidden)
  free = np.empty((h + 2, w + 2, 3), np.float32)
  free[...] = -_BIG
  inner = np.where(valid[..., None], carve[..., None] - layers[None, None, 1:], -_BIG)
  free[1:-1, 1:-1, 1:] = inner
  rays = _padded_rays(slice(0, h), slice(0, w), K)
  nodes = _nodes(rays, np.broadcast_to(layers, (h + 2, w + 2, 3)), pose)
  return free_space_boundary(free, nodes)


def object_undersurface(
  depth: np.ndarray, mask: np.ndarray, K: np.ndarray, pose: np.ndarray, epsilon: float, extent: float
) -> tuple[np.ndarray, np.ndarray]:
  """Boundary of the hidden slab [D + eps, D + eps + extent] behind the pixels in `mask`."""
  if not np.any(mask):
    return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
  rr, cc = np.nonzero(mask)
  rows, cols = slice(rr.min(), rr.max() + 1), slice(cc.min(), cc.max() + 1)
  m = mask[rows, cols]
  start = depth[rows, cols].astype(np.float64) + epsilon
  start = np.where(m, start, np.median(start[m]))
  delta = 0.5 * epsilon
  z = np.stack([start - delta, start + 0.5 * extent, start + extent + delta], -1)
  z = np.pad(z, ((1, 1), (1, 1), (0, 0)), mode="edge")
  slab = np.array([delta, -0.5 * extent, delta], np.float32)  # free, hidden, free
  free = np.where(_pad(m, False)[..., None], slab, _BIG).astype(np.float32)
  nodes = _nodes(_padded_rays(rows, cols, K), z, pose)
  return free_space_boundary(free, nodes)
