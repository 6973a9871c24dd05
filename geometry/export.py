"""Exporting and picturing the scene memory: per-object meshes (PLY / GLB via trimesh), a
labelled scene point cloud, and a rendered picture (surfaces in label colours, shaded by
orientation; the undersurface, i.e. unobserved space, in dark grey)."""

from __future__ import annotations

import pathlib

import numpy as np
import trimesh

from geometry.camera import pixel_rays
from geometry.render import NO_HIT, RenderItem, render_first_hit

_PALETTE = np.array(
  [
    [0.62, 0.62, 0.58],
    [0.90, 0.35, 0.30],
    [0.30, 0.65, 0.90],
    [0.95, 0.75, 0.25],
    [0.45, 0.80, 0.45],
    [0.75, 0.45, 0.85],
    [0.95, 0.55, 0.75],
    [0.40, 0.85, 0.80],
  ]
)
UNDERSURFACE_COLOUR = np.array([0.18, 0.18, 0.22])


def label_colour(label: int) -> np.ndarray:
  return _PALETTE[int(label) % len(_PALETTE)]


def export_memory(memory, directory, fmt: str = "ply") -> list[pathlib.Path]:
  """Write surface_<label>, undersurface_<label> (fmt "ply") or scene.glb (fmt "glb"), and
  scene_points.ply (fused surface points coloured by label). Returns the paths written."""
  if fmt not in ("ply", "glb"):
    raise ValueError(f"fmt must be 'ply' or 'glb', got {fmt!r}")
  out = pathlib.Path(directory)
  out.mkdir(parents=True, exist_ok=True)
  paths, scene = [], trimesh.Scene()
  for label in memory.labels:
    colour = (np.append(label_colour(label), 1.0) * 255).astype(np.uint8)
    for kind, mesh in (("surface", memory.surface_mesh(label)), ("undersurface", memory.undersurface_mesh(label))):
      if len(mesh.faces) == 0:
        continue
      mesh.visual.face_colors = (
        colour if kind == "surface" else (np.append(UNDERSURFACE_COLOUR, 1) * 255).astype(np.uint8)
      )
      if fmt == "ply":
        path = out / f"{kind}_{label}.ply"
        mesh.export(path)
        paths.append(path)
      else:
        scene.add_geometry(mesh, node_name=f"{kind}_{label}", geom_name=f"{kind}_{label}")
  if fmt == "glb":
    path = out / "scene.glb"
    scene.export(path)
    paths.append(path)
  pts, cols = [], []
  for label in memory.labels:
    p = memory.surface_points(label)
    pts.append(p)
    cols.append(np.repeat(label_colour(label)[None], len(p), 0))
  if pts and sum(len(p) for p in pts):
    path = out / "scene_points.ply"
    cloud = trimesh.PointCloud(np.concatenate(pts), colors=(np.concatenate(cols) * 255).astype(np.uint8))
    cloud.export(path)
    paths.append(path)
  return paths


def render_memory_picture(objects, K: np.ndarray, pose: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
  """(H, W, 3) float32 picture of ObjectGeometry list from a camera (black: nothing)."""
  items, colours = [], []
  for obj in objects:
    for (verts, faces), colour in ((obj.surface, label_colour(obj.label)), (obj.undersurface, UNDERSURFACE_COLOUR)):
      if len(faces):
        items.append(RenderItem(verts, faces, len(colours)))
        colours.append(colour)
  image = np.zeros(tuple(shape) + (3,), np.float32)
  if not items:
    return image
  code, depth = render_first_hit(items, K, pose, shape, znear=1e-2, zfar=1e3)
  hit = code != NO_HIT
  # Shade by the normal of the rendered depth (camera frame), lit from the camera.
  cam = pixel_rays(shape, K) * depth[..., None]
  n = np.cross(np.gradient(cam, axis=1), np.gradient(cam, axis=0))
  n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
  view = cam / np.maximum(np.linalg.norm(cam, axis=-1, keepdims=True), 1e-12)
  shade = 0.35 + 0.65 * np.abs((n * view).sum(-1))
  image[hit] = np.asarray(colours)[code[hit]] * shade[hit, None]
  return np.clip(image, 0, 1)
