"""A simulated cloth as a renderable, ray-castable mesh, and the flow of its pixels.

MuJoCo simulates a coarse grid (physics.ClothSpec); the picture uses a finer grid whose
vertices are fixed bilinear combinations of the simulated ones (`refine_matrix`), so the
rendered surface is exactly the ground-truth surface of every frame. Both sides are drawn
(the cloth is thin): every triangle appears twice, once per winding, so back-face culling
(which pyrender's SEG pass always applies) shows the side that faces the camera.

A cloth has no single SE(3): clips leave it out of `object_poses` (its motion is unknown
to anyone who reads `Clip.motions`), and its flow comes from the vertex motion: the
surface point under a pixel keeps its barycentric coordinates on its triangle.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from data_pipeline.synthetic import textures


def refine_matrix(count: int, factor: int) -> tuple[np.ndarray, np.ndarray]:
  """(W (n*n, count*count) bilinear weights, faces (F, 3)) of a `factor`-times finer grid."""
  n = (count - 1) * factor + 1
  u = np.arange(n) / factor  # coarse-grid coordinate of each fine row/column
  i0 = np.minimum(np.floor(u).astype(int), count - 2)
  a = u - i0
  W = np.zeros((n, n, count, count))
  for di, wi in ((0, 1 - a), (1, a)):
    for dj, wj in ((0, 1 - a), (1, a)):
      W[np.arange(n)[:, None], np.arange(n)[None, :], (i0 + di)[:, None], (i0 + dj)[None, :]] += (
        wi[:, None] * wj[None, :]
      )
  idx = np.arange(n * n).reshape(n, n)
  a_, b_, c_, d_ = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
  faces = np.concatenate([np.stack([a_, b_, c_], 1), np.stack([a_, c_, d_], 1)])
  return W.reshape(n * n, count * count), faces


@dataclasses.dataclass
class Cloth:
  label: int
  vertices: np.ndarray  # (T, V, 3) world positions of the render grid per frame
  faces: np.ndarray  # (F, 3) one winding; `mesh` adds the other
  colours: np.ndarray  # (V, 4) uint8 vertex colours (fixed on the material)
  grasp_vertex: int | None = None  # index into the simulated grid (not the render grid)
  grasp_points: np.ndarray | None = None  # (T, 3) world position of the grasped vertex per frame
  grasp_targets: np.ndarray | None = None  # (T, 3) where the grasp (a mocap body) was told to be

  def mesh(self, t: int, two_sided: bool = True) -> trimesh.Trimesh:
    """The world-space surface at frame t (both windings when `two_sided`)."""
    v = self.vertices[t]
    if not two_sided:
      return trimesh.Trimesh(v, self.faces, process=False)
    faces = np.concatenate([self.faces, self.faces[:, ::-1] + len(v)])
    mesh = trimesh.Trimesh(np.concatenate([v, v]), faces, process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.concatenate([self.colours, self.colours]))
    return mesh


def make_cloth(
  rng: np.random.Generator,
  label: int,
  sim_vertices: np.ndarray,
  count: int,
  factor: int = 3,
  grasp_vertex=None,
  grasp_targets=None,
) -> Cloth:
  """Cloth from the simulated (T, count*count, 3) vertices; colours patterned on the rest grid."""
  W, faces = refine_matrix(count, factor)
  fine = np.einsum("vc,tcx->tvx", W, sim_vertices)
  rest = fine[0] - fine[0].mean(axis=0)
  colours = textures.pattern_field(rng, rest * 2.0)
  rgba = np.concatenate([np.round(colours * 255), np.full((len(colours), 1), 255)], axis=1).astype(np.uint8)
  grasp = None if grasp_vertex is None else sim_vertices[:, grasp_vertex].copy()
  return Cloth(label, fine, faces, rgba, grasp_vertex, grasp, grasp_targets)


def cloth_moved_points(cloth: Cloth, t: int, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
  """Where the surface points seen along rays (N,) at frame t are at frame t+1 (NaN: missed).

  The rays (world origins, directions) are cast at the frame-t surface; each hit keeps its
  barycentric coordinates on its triangle, evaluated on the frame-(t+1) vertices.
  """
  out = np.full((len(origins), 3), np.nan)
  if len(origins) == 0:
    return out
  mesh = cloth.mesh(t, two_sided=False)
  loc, ray_idx, tri = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
  if len(ray_idx) == 0:
    return out
  bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
  nxt = cloth.vertices[t + 1][cloth.faces[tri]]  # (N, 3 corners, 3)
  out[ray_idx] = np.einsum("nc,ncx->nx", bary, nxt)
  return out
