"""A complete scene description from the memory mu (main text, "Extracting a Complete Scene
Description"): the fused scene map and each object's completed mesh, coloured from the
frames that saw them, exported (PLY / GLB) and pictured.

- `scene_map(memory, frames)`: every object's fused surface (world, current frame), one
  mesh, vertex colours from the RGB frames in which each vertex is visible (depth test).
- `object_mesh(memory, label, frames)`: the object's completed shape: its observed surface
  plus its undersurface (the boundary of the still-unobserved space behind it, carved by
  every view: object-centric novel views make it tighter). Observed vertices carry the
  frames' colours; inferred ones the nearest observed colour, darkened (seen vs completed).
- `export_extraction(...)`: scene_map and object_<label> files, each written to a temporary
  name and renamed (no half-written file). `render_mesh`, `turntable`: pictures.

`frames`: [(rgb (H, W, 3) [0, 1], depth (H, W), K, world-from-camera pose)], e.g. a rollout's
observed and predicted frames. The colours are a picture aid; the geometry is mu's own.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from geometry import validation
from geometry.export import label_colour

INFERRED_SHADE = 0.55  # completed (never observed) vertices: nearest observed colour times this


def _check_frames(frames):
  out = []
  for i, f in enumerate(frames or []):
    if len(f) != 4:
      raise ValueError(f"frames[{i}] must be (rgb, depth, K, pose), got {len(f)} items")
    rgb, depth, K, pose = f
    rgb, depth = np.asarray(rgb, np.float32), np.asarray(depth, np.float32)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:2]:
      raise ValueError(f"frames[{i}]: rgb (H, W, 3) and depth (H, W), got {rgb.shape}, {depth.shape}")
    out.append((rgb, depth, validation.check_intrinsics(K), validation.check_se3(f"frames[{i}] pose", pose)))
  return out


def colour_vertices(vertices: np.ndarray, frames, rel_tol: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
  """(colours (V, 3) float, seen (V,) bool): mean colour over the frames that see each vertex."""
  frames = _check_frames(frames)
  acc, count = np.zeros((len(vertices), 3)), np.zeros(len(vertices))
  for rgb, depth, K, pose in frames:
    cam = (vertices - pose[:3, 3]) @ pose[:3, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
      uv = cam @ K.T
      x, y = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    h, w = depth.shape
    c, r = np.round(x), np.round(y)
    ok = (z > 1e-6) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
    r, c = r[ok].astype(int), c[ok].astype(int)
    d = depth[r, c]
    vis = (d > 0) & (np.abs(d - z[ok]) <= rel_tol * z[ok])
    idx = np.nonzero(ok)[0][vis]
    acc[idx] += rgb[r[vis], c[vis]]
    count[idx] += 1
  seen = count > 0
  colours = np.zeros((len(vertices), 3))
  colours[seen] = acc[seen] / count[seen, None]
  return colours, seen


def _rgba(colours: np.ndarray) -> np.ndarray:
  return np.concatenate([np.round(np.clip(colours, 0, 1) * 255), np.full((len(colours), 1), 255)], 1).astype(np.uint8)


def scene_map(memory, frames=None) -> trimesh.Trimesh:
  """The fused scene: all objects' surfaces in one mesh (world, current frame), coloured."""
  kept = [(lab, memory.surface_mesh(lab)) for lab in memory.labels]
  kept = [(lab, m) for lab, m in kept if len(m.faces)]
  if not kept:
    raise ValueError("the memory holds no surface yet: integrate a frame first")
  mesh = trimesh.util.concatenate([m for _, m in kept])
  fallback = np.concatenate([np.repeat(label_colour(lab)[None], len(m.vertices), 0) for lab, m in kept])
  colours, seen = colour_vertices(mesh.vertices, frames)
  colours[~seen] = fallback[~seen]
  mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_rgba(colours))
  return mesh


def object_mesh(memory, label: int, frames=None) -> trimesh.Trimesh:
  """The completed object: observed surface + undersurface, coloured seen / inferred."""
  surface, under = memory.surface_mesh(label), memory.undersurface_mesh(label)
  parts = [m for m in (surface, under) if len(m.faces)]
  if not parts:
    raise ValueError(f"label {label} has neither surface nor hidden volume in the memory")
  mesh = trimesh.util.concatenate(parts)
  colours, seen = colour_vertices(mesh.vertices, frames)
  if not seen.any():
    colours[:], seen[:] = label_colour(label), True
  nearest = cKDTree(mesh.vertices[seen]).query(mesh.vertices[~seen])[1]
  colours[~seen] = colours[seen][nearest] * INFERRED_SHADE
  mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_rgba(colours))
  return mesh


def _export_atomic(mesh: trimesh.Trimesh, path: pathlib.Path) -> None:
  tmp = path.with_name(f".{path.name}.tmp")
  data = mesh.export(file_type=path.suffix[1:])
  with open(tmp, "wb") as f:
    f.write(data if isinstance(data, bytes) else data.encode())
  os.replace(tmp, path)


def export_extraction(memory, directory, frames=None, fmt: str = "ply", labels=None) -> dict[str, pathlib.Path]:
  """Write scene_map.<fmt> and object_<label>.<fmt> (fmt "ply" or "glb"); returns {name: path}."""
  if fmt not in ("ply", "glb"):
    raise ValueError(f"fmt must be 'ply' or 'glb', got {fmt!r}")
  out = pathlib.Path(directory)
  out.mkdir(parents=True, exist_ok=True)
  paths = {"scene_map": out / f"scene_map.{fmt}"}
  _export_atomic(scene_map(memory, frames), paths["scene_map"])
  for label in memory.labels if labels is None else labels:
    if label == 0:
      continue  # the room is the scene map's, not an object
    name = f"object_{int(label)}"
    paths[name] = out / f"{name}.{fmt}"
    _export_atomic(object_mesh(memory, int(label), frames), paths[name])
  return paths


def render_mesh(mesh: trimesh.Trimesh, K: np.ndarray, pose: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
  """(H, W, 3) float32 picture of a vertex-coloured mesh (OpenCV world-from-camera pose), white background."""
  from geometry.gl import offscreen_renderer, pyrender

  K, pose = validation.check_intrinsics(K), validation.check_se3("pose", pose)
  h, w = shape
  scene = pyrender.Scene(ambient_light=np.full(3, 0.4), bg_color=np.array([1.0, 1.0, 1.0, 1.0]))
  colours = np.asarray(mesh.visual.vertex_colors, np.float32) / 255.0
  material = pyrender.MetallicRoughnessMaterial(metallicFactor=0.0, roughnessFactor=0.9, doubleSided=True)
  prim = pyrender.Primitive(
    positions=np.asarray(mesh.vertices, np.float32),
    normals=np.asarray(mesh.vertex_normals, np.float32),
    indices=np.asarray(mesh.faces, np.uint32),
    color_0=colours,
    material=material,
  )
  scene.add(pyrender.Mesh([prim]))
  cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=0.01, zfar=100.0)
  gl_pose = pose @ np.diag([1.0, -1.0, -1.0, 1.0])
  scene.add(cam, pose=gl_pose)
  scene.add(pyrender.DirectionalLight(intensity=1.5), pose=gl_pose)
  colour, _ = offscreen_renderer(w, h).render(scene)
  return colour.astype(np.float32) / 255.0


def orbit_pose(centre: np.ndarray, distance: float, azimuth: float, elevation: float) -> np.ndarray:
  """World-from-camera (OpenCV) looking at `centre` from the given angles (world z up)."""
  d = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
  eye = np.asarray(centre, np.float64) + distance * d
  z = (centre - eye) / np.linalg.norm(centre - eye)
  x = np.cross(z, [0.0, 0.0, 1.0])
  x = x / max(np.linalg.norm(x), 1e-9)
  pose = np.eye(4)
  pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
  pose[:3, 3] = eye
  return pose


def turntable(mesh: trimesh.Trimesh, size: int = 128, views: int = 4, elevation_deg: float = 25.0) -> np.ndarray:
  """(size, views * size, 3) pictures of `mesh` from `views` azimuths around its centre."""
  # Robust framing: fused geometry from predicted depth has stray fragments far from the object.
  centre = np.median(mesh.vertices, axis=0)
  radius = max(float(np.percentile(np.linalg.norm(mesh.vertices - centre, axis=1), 95)), 1e-3)
  f = 0.5 * size / np.tan(np.deg2rad(25.0))
  K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
  dist = radius / np.sin(np.deg2rad(25.0)) * 1.1
  pics = [
    render_mesh(mesh, K, orbit_pose(centre, dist, 2 * np.pi * i / views, np.deg2rad(elevation_deg)), (size, size))
    for i in range(views)
  ]
  return np.concatenate(pics, axis=1)
