"""Undersurfaces of one depth map built directly as meshes (the default; fast and exact).

For a single view the carved free space {z < D(u) + epsilon} is star-shaped from the camera
centre, so the zero level set that marching cubes extracts from the frustum-aligned volume
(`frustum_volume.py`) is known in closed form: the height field of D + epsilon over the
valid pixels, closed by walls from its boundary edges to the camera centre. Building it
directly skips the volume and the level-set search (about 10x faster at 256x256) and puts
the frustum apex exactly at the camera. `tests/test_geometry_frustum.py` checks that both
constructions render the same first hits.

Orientation: front faces look into free space (docs/design.md §5).
"""

from __future__ import annotations

import numpy as np

from geometry.camera import pixel_rays, transform_points
from geometry.surface import compact, grid_triangles


def _shift(k: np.ndarray, di: int, dj: int) -> np.ndarray:
  """k[i + di, j + dj], False outside."""
  out = np.zeros_like(k)
  h, w = k.shape
  out[max(0, -di) : h - max(0, di), max(0, -dj) : w - max(0, dj)] = k[
    max(0, di) : h - max(0, -di) or None, max(0, dj) : w - max(0, -dj) or None
  ]
  return out


def _grid_mesh(mask: np.ndarray, cam_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(triangles facing the camera, boundary edges in their winding) over the masked pixels.

  The grid's two triangles per cell, T1 = (a, c, b) and T2 = (b, c, d) with a, b the cell's
  top pixels and c, d its bottom ones, have known neighbours, so boundary edges come from
  shifted masks rather than from a hash of all edges (5x faster)."""
  tris = grid_triangles(mask.shape)
  h, w = mask.shape
  keep = mask.ravel()[tris].all(1)
  k1, k2 = keep[: len(keep) // 2].reshape(h - 1, w - 1), keep[len(keep) // 2 :].reshape(h - 1, w - 1)
  t1, t2 = tris[: len(tris) // 2].reshape(h - 1, w - 1, 3), tris[len(tris) // 2 :].reshape(h - 1, w - 1, 3)
  a, c, b = t1[..., 0], t1[..., 1], t1[..., 2]
  d = t2[..., 2]
  edges = []
  for src, dst, own, neighbour in (
    (a, c, k1, _shift(k2, 0, -1)),
    (c, b, k1, k2),
    (b, a, k1, _shift(k2, -1, 0)),
    (b, c, k2, k1),
    (c, d, k2, _shift(k1, 1, 0)),
    (d, b, k2, _shift(k1, 0, 1)),
  ):
    m = own & ~neighbour
    edges.append(np.stack([src[m], dst[m]], 1))
  edges = np.concatenate(edges)
  tris = tris[keep]
  if len(tris) == 0:
    return tris, edges
  # All triangles of one depth map share one image-space winding, hence one facing (with
  # OpenCV axes and fx, fy > 0 the grid's winding faces the camera): a vote of a sample.
  sample = tris[:: max(1, len(tris) // 257)]
  v0, v1, v2 = (cam_points[sample[:, i]] for i in range(3))
  dot = np.einsum("ij,ij->i", np.cross(v1 - v0, v2 - v0), -v0)
  if np.sum(dot > 0) < np.sum(dot < 0):
    tris, edges = tris[:, [0, 2, 1]], edges[:, ::-1]
  return tris, edges


def background_undersurface(
  depth: np.ndarray,
  valid: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  epsilon: float,
  return_height_field: bool = False,
):
  """Boundary of everything the camera did not observe: D + eps height field + apex walls.

  With `return_height_field`, also a (F,) bool mask of the faces that lie behind observed
  surfaces (the height field, as opposed to the frustum walls)."""
  empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
  if return_height_field:
    empty = empty + (np.zeros(0, bool),)
  n = valid.size
  cam = pixel_rays(valid.shape, K).reshape(-1, 3) * (depth.ravel() + np.float32(epsilon))[:, None]
  tris, edges = _grid_mesh(valid, cam)  # the height field is seen from free space: face the camera
  if len(tris) == 0:
    return empty
  apex = np.full((len(edges), 1), n)
  walls = np.concatenate([edges[:, [1]], edges[:, [0]], apex], 1)
  verts = np.concatenate([cam, np.zeros((1, 3))])
  faces = np.concatenate([tris, walls])
  verts, faces, _ = compact(verts, faces)
  out = transform_points(pose, verts), faces
  if return_height_field:
    out = out + (np.arange(len(faces)) < len(tris),)
  return out


def object_undersurface(
  depth: np.ndarray, mask: np.ndarray, K: np.ndarray, pose: np.ndarray, epsilon: float, extent: float
) -> tuple[np.ndarray, np.ndarray]:
  """Boundary of the hidden slab [D + eps, D + eps + extent] behind the pixels in `mask`."""
  empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
  if not np.any(mask):
    return empty
  rr, cc = np.nonzero(mask)
  rows, cols = slice(rr.min(), rr.max() + 1), slice(cc.min(), cc.max() + 1)
  m = mask[rows, cols]
  n = m.size
  rays = pixel_rays(depth.shape, K)[rows, cols].reshape(-1, 3)
  start = depth[rows, cols].astype(np.float64).ravel() + epsilon
  front = rays * start[:, None]
  back = rays * (start + extent)[:, None]
  if m.shape[0] < 2 or m.shape[1] < 2:
    return empty
  tris, edges = _grid_mesh(m, front)  # the front cap looks at the camera, out of the slab
  if len(tris) == 0:
    return empty
  a, b = edges[:, 0], edges[:, 1]
  walls = np.concatenate([np.stack([b, a, a + n], 1), np.stack([b, a + n, b + n], 1)])
  faces = np.concatenate([tris, tris[:, [0, 2, 1]] + n, walls])
  verts = np.concatenate([front, back])
  verts, faces, _ = compact(verts, faces)
  return transform_points(pose, verts), faces
