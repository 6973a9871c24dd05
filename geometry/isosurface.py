"""Marching cubes on a sampled free-space field, oriented for back-face-culled rendering.

The field is positive in observed (free) space and negative in unobserved (hidden) space;
its zero level set is the undersurface. Faces are wound so that their front faces look
into free space (docs/design.md §5): a ray leaving free space into hidden space hits a
front face, a camera standing in hidden space sees through the wall from behind.
"""

from __future__ import annotations

import numpy as np
from skimage import measure

from geometry.camera import transform_points


def _signed_volume_sign(node_positions: np.ndarray) -> float:
  """Sign of the Jacobian of index space -> world at one interior cell."""
  p = node_positions
  i = tuple(s // 2 for s in p.shape[:3])
  o = p[i]
  e0 = p[(i[0] + 1, i[1], i[2])] - o
  e1 = p[(i[0], i[1] + 1, i[2])] - o
  e2 = p[(i[0], i[1], i[2] + 1)] - o
  return float(np.sign(np.dot(np.cross(e0, e1), e2)))


def _interpolate_nodes(node_positions: np.ndarray, verts: np.ndarray) -> np.ndarray:
  """World positions of fractional index-space vertices by trilinear interpolation of nodes."""
  shape = np.array(node_positions.shape[:3])
  lo = np.clip(np.floor(verts).astype(np.int64), 0, shape - 2)
  frac = verts - lo
  out = np.zeros((len(verts), 3))
  for corner in range(8):
    offs = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
    w = np.prod(np.where(offs, frac, 1.0 - frac), axis=1)
    nz = w > 0
    if not np.any(nz):
      continue
    idx = lo[nz] + offs
    out[nz] += w[nz, None] * node_positions[idx[:, 0], idx[:, 1], idx[:, 2]]
  return out


def free_space_boundary(
  free: np.ndarray, node_positions=None, *, origin=None, spacing=None, transform=None
) -> tuple[np.ndarray, np.ndarray]:
  """(vertices (V, 3) world, faces (F, 3) int32) of the zero level set of `free`.

  Index space maps to world either through explicit `node_positions` (X, Y, Z, 3), used by
  frustum-aligned volumes, or through an axis-aligned grid (`origin`, `spacing`) optionally
  followed by a rigid `transform` (world-from-grid). The volume is padded with hidden
  space so the surface is closed, and a volume with no crossing gives an empty mesh
  (marching cubes would raise).
  """
  free = np.asarray(free, dtype=np.float32)
  empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
  if free.size == 0 or not (free.max() > 0 and free.min() < 0):
    return empty
  verts, faces, _, _ = measure.marching_cubes(free, level=0.0, allow_degenerate=False)
  if len(faces) == 0:
    return empty
  if node_positions is not None:
    world = _interpolate_nodes(node_positions, verts.astype(np.float64))
    sign = _signed_volume_sign(node_positions)
  else:
    world = np.asarray(origin, np.float64) + verts.astype(np.float64) * np.asarray(spacing, np.float64)
    sign = 1.0
    if transform is not None:
      world = transform_points(transform, world)
  faces = faces.astype(np.int32)
  # skimage (gradient_direction="descent") winds faces so that their right-hand normals
  # point towards increasing values, i.e. into free space in index space; a mirroring
  # index -> world map (frustum volumes index (row, col, z)) reverses that.
  if sign < 0:
    faces = faces[:, [0, 2, 1]]
  return world, faces
