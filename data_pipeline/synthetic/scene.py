"""A procedural scene: a textured room, 2-8 primitive objects, rigid motions, a camera path.

World frame: z up, floor at z = 0. Label 0 is the room (floor, walls, ceiling: static
background); objects are labelled 1..N. Everything is a pure function of the seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from data_pipeline.synthetic import textures
from data_pipeline.synthetic.cameras import sample_view
from data_pipeline.synthetic.config import SyntheticConfig
from data_pipeline.synthetic.placement import free_spot, resting_pose

SHAPES = ("box", "sphere", "cylinder", "capsule", "cone", "torus")
_VERTEX_SPACING = 0.04  # objects are subdivided so vertex-colour patterns have detail


@dataclasses.dataclass
class SceneObject:
  label: int
  shape: str
  mesh: trimesh.Trimesh  # in the object's own frame, vertex colours set
  pose0: np.ndarray  # (4, 4) world-from-object at frame 0
  velocity: np.ndarray  # (3,) world translation per frame
  spin_axis: np.ndarray  # (3,) unit axis in the object frame
  spin_rate: float  # radians per frame

  def pose(self, t: float) -> np.ndarray:
    """World-from-object at frame t: constant-velocity translation, spin about own centre."""
    spin = trimesh.transformations.rotation_matrix(self.spin_rate * t, self.spin_axis)
    pose = self.pose0 @ spin
    pose[:3, 3] = self.pose0[:3, 3] + self.velocity * t
    return pose


@dataclasses.dataclass
class RoomSurface:
  mesh: trimesh.Trimesh  # world frame, UV-textured quad
  texture: np.ndarray  # (S, S, 3) uint8


@dataclasses.dataclass
class SyntheticScene:
  seed: int
  config: SyntheticConfig
  room: list[RoomSurface]
  objects: list[SceneObject]
  K: np.ndarray
  camera_poses: np.ndarray  # (T, 4, 4) world-from-camera
  trajectory: str
  light_direction: np.ndarray  # (3,) world direction the sun shines towards
  light_intensity: float

  @property
  def labels(self) -> np.ndarray:
    return np.array([o.label for o in self.objects], dtype=np.int32)

  def object_poses(self, t: int) -> np.ndarray:
    return np.stack([o.pose(t) for o in self.objects])

  def world_meshes(self, t: int) -> list[tuple[int, trimesh.Trimesh]]:
    """(label, mesh in world coordinates) at frame t: ground truth for ray casting."""
    out = [(0, s.mesh.copy()) for s in self.room]
    for o in self.objects:
      out.append((o.label, o.mesh.copy().apply_transform(o.pose(t))))
    return out


def _quad(corners: np.ndarray, uv_scale: float) -> trimesh.Trimesh:
  """Two-triangle quad from 4 corners (counter-clockwise seen from the room's inside)."""
  faces = np.array([[0, 1, 2], [0, 2, 3]])
  edge_u = np.linalg.norm(corners[1] - corners[0])
  edge_v = np.linalg.norm(corners[3] - corners[0])
  uv = np.array([[0, 0], [edge_u, 0], [edge_u, edge_v], [0, edge_v]]) / uv_scale
  mesh = trimesh.Trimesh(corners, faces, process=False)
  mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
  return mesh


def _room(rng: np.random.Generator, patterns: tuple[str, ...] = textures.PATTERNS) -> list[RoomSurface]:
  half = rng.uniform(4.5, 6.5)
  height = rng.uniform(3.0, 4.0)
  h, z = half, height
  quads = {  # corners ordered so normals point into the room
    "floor": [[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]],
    "ceiling": [[-h, -h, z], [-h, h, z], [h, h, z], [h, -h, z]],
    "wall_y-": [[-h, -h, 0], [-h, -h, z], [h, -h, z], [h, -h, 0]],
    "wall_y+": [[h, h, 0], [h, h, z], [-h, h, z], [-h, h, 0]],
    "wall_x-": [[-h, h, 0], [-h, h, z], [-h, -h, z], [-h, -h, 0]],
    "wall_x+": [[h, -h, 0], [h, -h, z], [h, h, z], [h, h, 0]],
  }
  surfaces = []
  for name, corners in quads.items():
    corners = np.asarray(corners, dtype=np.float64)
    mesh = _quad(corners, uv_scale=rng.uniform(1.0, 3.0))
    # (the floor's coin is drawn whatever the patterns: with all of them, the draws stay those
    # of earlier versions, so the default world's clips are unchanged)
    checker_floor = name == "floor" and rng.uniform() < 0.5
    pattern = "checker" if checker_floor and "checker" in patterns else None
    surfaces.append(RoomSurface(mesh, textures.texture_image(rng, 128, pattern, patterns)))  # tiles repeat
  return surfaces


def _primitive(rng: np.random.Generator, shape: str, patterns: tuple[str, ...] = textures.PATTERNS) -> trimesh.Trimesh:
  s = rng.uniform(0.25, 0.55)  # characteristic half-size
  if shape == "box":
    mesh = trimesh.creation.box(extents=rng.uniform(0.8, 2.0, size=3) * s)
  elif shape == "sphere":
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=s)
  elif shape == "cylinder":
    mesh = trimesh.creation.cylinder(
      radius=s * rng.uniform(0.5, 1.0), height=2 * s * rng.uniform(0.6, 1.5), sections=48
    )
  elif shape == "capsule":
    mesh = trimesh.creation.capsule(radius=s * 0.5, height=2 * s * rng.uniform(0.5, 1.2), count=[24, 24])
  elif shape == "cone":
    mesh = trimesh.creation.cone(radius=s, height=2 * s * rng.uniform(0.8, 1.6), sections=48)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
  elif shape == "torus":
    mesh = trimesh.creation.torus(
      major_radius=s, minor_radius=s * rng.uniform(0.25, 0.45), major_sections=48, minor_sections=24
    )
  else:
    raise ValueError(f"unknown shape {shape!r}")
  return vertex_coloured(rng, mesh, patterns)


def vertex_coloured(rng: np.random.Generator, mesh: trimesh.Trimesh, patterns: tuple[str, ...]) -> trimesh.Trimesh:
  """The mesh subdivided (so vertex-colour patterns have detail) and coloured with a pattern."""
  vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=_VERTEX_SPACING * 3)
  mesh = trimesh.Trimesh(vertices, faces, process=True)
  colours = textures.pattern_field(rng, mesh.vertices, choices=patterns)
  rgba = np.concatenate([np.round(colours * 255), np.full((len(colours), 1), 255)], axis=1)
  mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba.astype(np.uint8))
  return mesh


def _place_objects(rng: np.random.Generator, cfg: SyntheticConfig) -> list[SceneObject]:
  n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
  objects: list[SceneObject] = []
  footprints: list[tuple[np.ndarray, float]] = []
  for label in range(1, n + 1):
    shape = SHAPES[rng.integers(len(SHAPES))]
    mesh = _primitive(rng, shape, cfg.patterns)
    yaw = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1])
    if shape in ("torus", "cylinder", "capsule") and rng.uniform() < 0.4:  # some lie on their side
      yaw = yaw @ trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    # (no margin and 50 tries: the draws of earlier versions, so the procedural clips stay the same)
    xy = free_spot(rng, footprints, radius, 1.4, margin=0.0, tries=50)
    footprints.append((xy, radius))
    pose0 = resting_pose(mesh, yaw[:3, :3], xy)
    moving = rng.uniform() >= cfg.static_object_prob
    velocity, spin_axis, spin_rate = np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.0
    if moving:
      heading = rng.uniform(0, 2 * np.pi)
      velocity = rng.uniform(0.2, 1.0) * cfg.max_speed * np.array([np.cos(heading), np.sin(heading), 0.0])
      spin_rate = np.deg2rad(rng.uniform(-cfg.max_spin_deg, cfg.max_spin_deg))
      spin_axis = yaw[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # about the world vertical
      if rng.uniform() < cfg.tumble_prob:  # tumbling objects float clear of the floor
        spin_axis = rng.normal(size=3)
        spin_axis /= np.linalg.norm(spin_axis)
        pose0[2, 3] = radius + rng.uniform(0.0, 0.3)
    objects.append(SceneObject(label, shape, mesh, pose0, velocity, spin_axis, spin_rate))
  return objects


def sample_scene(seed: int, cfg: SyntheticConfig = SyntheticConfig()) -> SyntheticScene:
  """The scene of clip `seed`: deterministic, independent of anything but (seed, cfg)."""
  rng = np.random.default_rng(seed)
  room = _room(rng, cfg.patterns)
  objects = _place_objects(rng, cfg)
  return SyntheticScene(seed=seed, config=cfg, room=room, objects=objects, **sample_view(rng, cfg))
