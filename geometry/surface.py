"""Per-object surface meshes from one depth map (the supplementary's S_0^(o)).

Adjacent same-label pixels are triangulated; a triangle is kept only if its normal is within
`max_angle_deg` of the direction back to the camera: steeper triangles are either grazing
surfaces (unreliable depth) or bridges across a depth discontinuity inside one label.
Triangles are wound so that their front face looks at the camera that observed them (the
renderer culls back faces; see docs/design.md §5).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np


@dataclasses.dataclass
class SurfaceMesh:
  """A triangle mesh of one label; `pixels` is each vertex's flat source-pixel index."""

  label: int
  vertices: np.ndarray  # (V, 3) float64
  faces: np.ndarray  # (F, 3) int32, front faces towards the observing camera
  pixels: np.ndarray  # (V,) int64 index into the (H*W) source image


@functools.lru_cache(maxsize=8)
def _grid_triangles(h: int, w: int) -> np.ndarray:
  idx = np.arange(h * w, dtype=np.int32).reshape(h, w)
  a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
  c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
  tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
  tris.flags.writeable = False
  return tris


def grid_triangles(shape: tuple[int, int]) -> np.ndarray:
  """(2*(H-1)*(W-1), 3) int32 flat pixel indices of the two triangles of every 2x2 pixel
  block: first all T1 = (a, c, b), then all T2 = (b, c, d), a, b the block's top pixels."""
  return _grid_triangles(int(shape[0]), int(shape[1]))


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(used vertices, faces re-indexed, indices of the used vertices)."""
  if faces.size * 16 < len(vertices):  # few faces: sorting them beats a pass over all vertices
    index, inverse = np.unique(faces, return_inverse=True)
    return vertices[index], inverse.reshape(faces.shape).astype(np.int32), index
  used = np.zeros(len(vertices), bool)
  used[faces] = True
  remap = np.cumsum(used, dtype=np.int64) - 1
  index = np.flatnonzero(used)
  return vertices[index], remap[faces].astype(np.int32), index


def _cell_triangle_keep(points, valid, seg, camera_centre, cos_min):
  """Per cell, ((keep T1, flip T1), (keep T2, flip T2)) as (H-1, W-1) bool arrays.

  Works on shifted views of the pixel grid, one coordinate at a time (no gathers, no
  reductions over a length-3 axis, both slow in NumPy): T1 = (a, c, b), T2 = (b, c, d)."""
  px, py, pz = (points[..., i] - camera_centre[i] for i in range(3))  # camera at the origin
  corner = {
    "a": (slice(None, -1), slice(None, -1)),
    "b": (slice(None, -1), slice(1, None)),
    "c": (slice(1, None), slice(None, -1)),
    "d": (slice(1, None), slice(1, None)),
  }
  out = []
  for names in (("a", "c", "b"), ("b", "c", "d")):
    s0, s1, s2 = (corner[n] for n in names)
    ok = valid[s0] & valid[s1] & valid[s2] & (seg[s0] == seg[s1]) & (seg[s0] == seg[s2])
    ax, ay, az = px[s0], py[s0], pz[s0]
    e1x, e1y, e1z = px[s1] - ax, py[s1] - ay, pz[s1] - az
    e2x, e2y, e2z = px[s2] - ax, py[s2] - ay, pz[s2] - az
    nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
    cx, cy, cz = ax + (e1x + e2x) / 3, ay + (e1y + e2y) / 3, az + (e1z + e2z) / 3  # centroid
    dot = -(nx * cx + ny * cy + nz * cz)  # normal . (camera - centroid)
    norm2 = (nx * nx + ny * ny + nz * nz) * (cx * cx + cy * cy + cz * cz)
    # |cos| > cos_min  <=>  dot^2 > cos_min^2 |n|^2 |to_cam|^2 (no sqrt, no division)
    good = ok & (dot * dot > (cos_min * cos_min) * norm2) & (norm2 > 0)
    out.append((good, dot < 0))
  return out


def surface_meshes(
  points: np.ndarray, valid: np.ndarray, seg: np.ndarray, camera_centre: np.ndarray, max_angle_deg: float = 80.0
) -> dict[int, SurfaceMesh]:
  """{label: SurfaceMesh} from (H, W, 3) world points, (H, W) validity and (H, W) labels."""
  h, w = valid.shape
  valid = valid & np.isfinite(points[..., 0]) & np.isfinite(points[..., 1]) & np.isfinite(points[..., 2])
  (k1, f1), (k2, f2) = _cell_triangle_keep(
    points, valid, seg, np.asarray(camera_centre, points.dtype), np.cos(np.deg2rad(max_angle_deg))
  )
  tris = grid_triangles((h, w))
  keep = np.concatenate([k1.ravel(), k2.ravel()])
  flip = np.concatenate([f1.ravel(), f2.ravel()])[keep]
  tris = tris[keep]
  tris = np.where(flip[:, None], tris[:, [0, 2, 1]], tris)
  pts = points.reshape(-1, 3)
  labels_of_tris = seg.ravel()[tris[:, 0]]
  out = {}
  for label in np.unique(labels_of_tris):
    verts, faces, index = compact(pts, tris[labels_of_tris == label])
    out[int(label)] = SurfaceMesh(int(label), verts, faces, index)
  return out
