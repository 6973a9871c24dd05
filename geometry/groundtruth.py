"""Exact ground truth for Gamma and mu by ray casting trimesh meshes (Embree when installed).

Independent of the code under test on purpose: it imports nothing from `geometry` and uses
no renderer, no depth-map triangulation and no voxels, only rays against the true meshes.

    gt = GroundTruth(meshes_src, meshes_tgt, K, pose, target_pose, shape, motions)
    report = evaluate(cond, gt)   # precision, recall, flow and depth errors as in issue #3
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh


def _pixel_rays(K: np.ndarray, pose: np.ndarray, shape: tuple[int, int]):
  h, w = shape
  cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
  cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], -1).reshape(-1, 3)
  dirs = cam @ pose[:3, :3].T
  return np.broadcast_to(pose[:3, 3], dirs.shape).copy(), dirs


class MeshScene:
  """Labelled world meshes behind one ray intersector: first hits with their labels."""

  def __init__(self, meshes: list[tuple[int, trimesh.Trimesh]]):
    verts, faces, labels, offset = [], [], [], 0
    for label, mesh in meshes:
      verts.append(np.asarray(mesh.vertices, np.float64))
      faces.append(np.asarray(mesh.faces) + offset)
      labels.append(np.full(len(mesh.faces), label, np.int64))
      offset += len(mesh.vertices)
    self.mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    self.face_label = np.concatenate(labels)

  def first_hit(self, origins: np.ndarray, dirs: np.ndarray):
    """(t along dirs (N,) inf if none, label (N,) -1 if none) of the first hits."""
    n = len(origins)
    t = np.full(n, np.inf)
    label = np.full(n, -1, np.int64)
    tri, ray, loc = self.mesh.ray.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    if len(ray):
      # Embree works in float32: refine t exactly against the hit triangle's plane.
      v = self.mesh.vertices[self.mesh.faces[tri]]
      normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
      denom = np.einsum("ij,ij->i", normal, dirs[ray])
      with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.einsum("ij,ij->i", normal, v[:, 0] - origins[ray]) / denom
      rough = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray]) / np.einsum("ij,ij->i", dirs[ray], dirs[ray])
      t[ray] = np.where(np.isfinite(exact), exact, rough)
      label[ray] = self.face_label[tri]
    return t, label


def _apply(transform, points):
  return points @ transform[:3, :3].T + transform[:3, 3]


@dataclasses.dataclass
class GroundTruth:
  """Per-pixel truth for a source view, a target view and object motions.

  `motions` None = static scene; otherwise {label: SE(3)} for the labels whose motion is
  *given to the code under test* (the meshes themselves move however they truly move).
  """

  source_depth: np.ndarray  # (H, W) z-depth of the source view, 0 where no hit
  source_seg: np.ndarray  # (H, W) labels, -1 where no hit
  flow: np.ndarray  # (H, W, 2) true flow of known-motion source pixels (NaN elsewhere)
  flow_defined: np.ndarray  # (H, W) source pixels with a hit and known motion
  target_depth: np.ndarray  # (H, W) true target z-depth
  target_seg: np.ndarray
  covisible: np.ndarray  # (H, W) target pixels whose first hit was visible in the source, known motion

  @classmethod
  def build(
    cls,
    meshes_src,
    meshes_tgt,
    K,
    pose,
    target_pose,
    shape,
    motions=None,
    true_motions=None,
    visibility_tol: float = 1e-3,
    other_source_poses=(),
  ) -> GroundTruth:
    """`true_motions`: {label: SE(3)} how each object really moved (default: `motions`).
    `other_source_poses`: more cameras of the (static) source scene; covisible then means
    seen by any source camera (the memory's ground truth)."""
    K, pose, target_pose = (np.asarray(a, np.float64) for a in (K, pose, target_pose))
    true_motions = motions if true_motions is None else true_motions
    src, tgt = MeshScene(meshes_src), MeshScene(meshes_tgt)
    h, w = shape

    def known(labels):
      if motions is None:
        return labels >= 0
      return np.isin(labels, list(motions.keys())) & (labels >= 0)

    def motion(label):
      if true_motions is None or label not in true_motions:
        return np.eye(4)
      return np.asarray(true_motions[label], np.float64)

    o, d = _pixel_rays(K, pose, shape)
    t, lab = src.first_hit(o, d)
    hit = np.isfinite(t)
    src_pts = o + d * np.where(hit, t, 0)[:, None]
    flow = np.full((h * w, 2), np.nan)
    defined = hit & known(lab)
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    for label in np.unique(lab[defined]):
      m = defined & (lab == label)
      p = _apply(motion(int(label)), src_pts[m])
      cam = (p - target_pose[:3, 3]) @ target_pose[:3, :3]
      uv = np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], -1)
      flow[m] = uv - np.stack([cols.ravel()[m], rows.ravel()[m]], -1)
      defined[np.nonzero(m)[0][cam[:, 2] <= 0]] = False

    ot, dt = _pixel_rays(K, target_pose, shape)
    tt, labt = tgt.first_hit(ot, dt)
    hit_t = np.isfinite(tt)
    tgt_pts = ot + dt * np.where(hit_t, tt, 0)[:, None]
    covisible = np.zeros(h * w, bool)
    candidates = hit_t & known(labt)
    back = np.zeros((h * w, 3))
    for label in np.unique(labt[candidates]):
      m = candidates & (labt == label)
      back[m] = _apply(np.linalg.inv(motion(int(label))), tgt_pts[m])
    idx = np.nonzero(candidates)[0]
    for src_pose in (pose,) + tuple(np.asarray(p, np.float64) for p in other_source_poses):
      if not len(idx):
        break
      p = back[idx]
      cam = (p - src_pose[:3, 3]) @ src_pose[:3, :3]
      in_front = cam[:, 2] > 0
      with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
        v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
      inside = in_front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
      ray_d = p - src_pose[:3, 3]
      dist = np.linalg.norm(ray_d, axis=1)
      ray_d /= np.maximum(dist, 1e-12)[:, None]
      ts, ls = src.first_hit(np.broadcast_to(src_pose[:3, 3], ray_d.shape).copy(), ray_d)
      seen = np.abs(ts - dist) <= visibility_tol * dist + 1e-6
      covisible[idx] |= inside & seen & (ls == labt[idx])

    z_src = np.where(hit, t, 0.0)  # dirs have camera z = 1, so t is z-depth
    z_tgt = np.where(hit_t, tt, 0.0)
    return cls(
      z_src.reshape(h, w).astype(np.float32),
      lab.reshape(h, w),
      flow.reshape(h, w, 2),
      defined.reshape(h, w),
      z_tgt.reshape(h, w),
      labt.reshape(h, w),
      covisible.reshape(h, w),
    )


def evaluate(cond, gt: GroundTruth) -> dict:
  """Issue #3's figures for one Conditioning against its ground truth."""
  fv = cond.flow_valid
  both = fv & gt.flow_defined
  err = np.linalg.norm(cond.flow - gt.flow, axis=-1)[both]
  dv = cond.depth_valid
  with np.errstate(divide="ignore", invalid="ignore"):
    rel = np.abs(cond.depth - gt.target_depth)[dv] / gt.target_depth[dv]
  tp = int(np.sum(dv & gt.covisible))
  return {
    "flow_max_err_px": float(err.max()) if err.size else 0.0,
    "flow_median_err_px": float(np.median(err)) if err.size else 0.0,
    "flow_coverage": float(both.sum() / max(gt.flow_defined.sum(), 1)),
    "flow_on_undefined": int(np.sum(fv & ~gt.flow_defined)),
    "depth_rel_err_median": float(np.median(rel)) if rel.size else 0.0,
    "depth_rel_err_p99": float(np.percentile(rel, 99)) if rel.size else 0.0,
    "precision": float(tp / max(dv.sum(), 1)),
    "recall": float(tp / max(gt.covisible.sum(), 1)),
    "valid_fraction": float(dv.mean()),
    "covisible_fraction": float(gt.covisible.mean()),
  }


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """World-from-camera pose in OpenCV axes (x right, y down, z towards `target`)."""
  eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
  z = (target - eye) / np.linalg.norm(target - eye)
  x = np.cross(z, up)
  x /= np.linalg.norm(x)
  pose = np.eye(4)
  pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
  pose[:3, 3] = eye
  return pose


def toy_world() -> list[tuple[int, trimesh.Trimesh]]:
  """A small test world: a floor and a back wall (label 0) and three primitives (1, 2, 3)."""
  floor = trimesh.Trimesh([[-8, -8, 0], [8, -8, 0], [8, 8, 0], [-8, 8, 0]], [[0, 1, 2], [0, 2, 3]])
  wall = trimesh.Trimesh([[-8, 4, 0], [8, 4, 0], [8, 4, 5], [-8, 4, 5]], [[0, 2, 1], [0, 3, 2]])
  room = trimesh.util.concatenate([floor, wall])
  sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.45).apply_translation([0.0, 0.3, 0.45])
  box = trimesh.creation.box(extents=[0.6, 0.5, 0.7]).apply_translation([1.1, 0.8, 0.35])
  cylinder = trimesh.creation.cylinder(radius=0.3, height=0.9, sections=64).apply_translation([-1.1, 0.6, 0.45])
  return [(0, room), (1, sphere), (2, box), (3, cylinder)]


def intrinsics(size: int, fov_deg: float = 60.0) -> np.ndarray:
  f = 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)
  c = (size - 1) / 2.0
  return np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])


def moved(meshes, motions) -> list[tuple[int, trimesh.Trimesh]]:
  """The meshes after {label: SE(3)} (labels not in motions stay)."""
  out = []
  for label, mesh in meshes:
    m = mesh.copy()
    if motions is not None and label in motions:
      m.apply_transform(np.asarray(motions[label], np.float64))
    out.append((label, m))
  return out


CASES = ("static", "object", "joint", "partial")


@dataclasses.dataclass
class Scenario:
  """Inputs for the code under test plus their ground truth."""

  case: str
  depth: np.ndarray
  seg: np.ndarray
  K: np.ndarray
  pose: np.ndarray
  target_pose: np.ndarray
  motions: dict | None  # what the code under test is told
  gt: GroundTruth


def scenario(scene, case: str, t0: int = 0, t1: int = 3) -> Scenario:
  """One of issue #3's four motion cases between frames t0 and t1 of a scene.

  `scene` is duck-typed like data_pipeline.synthetic.SyntheticScene: world_meshes(t),
  camera_poses, K, labels, object_poses(t), config.size.
    static:  objects frozen at t0, camera t0 -> t1, motions None
    object:  camera fixed at t0, objects t0 -> t1, all motions given
    joint:   camera and objects t0 -> t1, all motions given
    partial: as joint, but the motion of the first moving object is withheld
  """
  if case not in CASES:
    raise ValueError(f"case must be one of {CASES}, got {case!r}")
  size = int(scene.config.size)
  K = np.asarray(scene.K, np.float64)
  pose = scene.camera_poses[t0]
  target_pose = pose if case == "object" else scene.camera_poses[t1]
  src = scene.world_meshes(t0)
  true = {0: np.eye(4)}
  p0, p1 = scene.object_poses(t0), scene.object_poses(t1)
  for label, a, b in zip(scene.labels, p0, p1):
    true[int(label)] = b @ np.linalg.inv(a)
  if case == "static":
    given, true, tgt = None, None, src
  else:
    tgt = scene.world_meshes(t1)
    given = dict(true)
    if case == "partial":
      movers = [k for k, m in true.items() if k != 0 and not np.allclose(m, np.eye(4))]
      given.pop(movers[0] if movers else max(true))
  gt = GroundTruth.build(src, tgt, K, pose, target_pose, (size, size), motions=given, true_motions=true)
  return Scenario(case, gt.source_depth, np.maximum(gt.source_seg, 0).astype(np.int32), K, pose, target_pose, given, gt)


class SurfaceDistance:
  """Distance of points to the nearest true surface, exact within the k nearest triangles
  of a remesh to `max_edge` (no rtree needed). Build once per world, call many times."""

  def __init__(self, meshes: list[tuple[int, trimesh.Trimesh]], max_edge: float = 0.05, k: int = 8):
    from scipy.spatial import cKDTree

    tris = []
    for _, mesh in meshes:
      v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge)
      tris.append(np.asarray(v)[np.asarray(f)])
    self.triangles = np.concatenate(tris)
    self.tree = cKDTree(self.triangles.mean(1))
    self.k = min(k, len(self.triangles))

  def __call__(self, points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, np.float64).reshape(-1, 3)
    _, idx = self.tree.query(points, k=self.k)
    idx = idx.reshape(len(points), -1)
    best = np.full(len(points), np.inf)
    for j in range(idx.shape[1]):
      closest = trimesh.triangles.closest_point(self.triangles[idx[:, j]], points)
      best = np.minimum(best, np.linalg.norm(closest - points, axis=1))
    return best


def surface_distance(meshes, points, max_edge: float = 0.05, k: int = 8) -> np.ndarray:
  """(N,) distance of each point to the nearest true surface (see SurfaceDistance)."""
  return SurfaceDistance(meshes, max_edge, k)(points)


def surface_samples(meshes: list[tuple[int, trimesh.Trimesh]], spacing: float = 0.02, seed: int = 0):
  """(points (N, 3), labels (N,)) sampled uniformly on the true surfaces, about `spacing` apart."""
  pts, labels = [], []
  for label, mesh in meshes:
    n = max(1, int(mesh.area / spacing**2))
    p, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    pts.append(np.asarray(p))
    labels.append(np.full(len(p), label))
  return np.concatenate(pts), np.concatenate(labels)


def visible_from(
  meshes: list[tuple[int, trimesh.Trimesh]],
  points: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  shape: tuple[int, int],
  tol: float = 1e-3,
) -> np.ndarray:
  """(N,) whether each surface point is seen by the camera (in the image, nothing in front)."""
  scene = MeshScene(meshes)
  h, w = shape
  cam = (points - pose[:3, 3]) @ pose[:3, :3]
  with np.errstate(divide="ignore", invalid="ignore"):
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
  inside = (cam[:, 2] > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
  d = points - pose[:3, 3]
  dist = np.linalg.norm(d, axis=1)
  t, _ = scene.first_hit(np.broadcast_to(pose[:3, 3], d.shape).copy(), d / dist[:, None])
  return inside & (t >= dist * (1 - tol) - 1e-6)
