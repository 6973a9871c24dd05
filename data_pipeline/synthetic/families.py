"""Physics-driven clip families: collisions, drops and stacks, agents, deformables (MuJoCo).

The procedural family (scene.py) moves objects on scripted paths; these simulate them:
- `collision`: one object (the driven one, label 1) is thrown at a cluster of others, which
  respond; the room's walls bound everything.
- `drop`: objects fall from staggered heights onto each other and the floor, bounce, settle.
- `agents`: every object is moved by its own random controller (piecewise-constant target
  velocities and turning torques), so the future is uncertain; label 1 is the one "we" drive.
- `deformable`: a cloth (MuJoCo flex) lies on the floor or drapes over a box; one vertex is
  grasped and moved on a path (lifted and dragged) and the rest deforms. The cloth has no
  SE(3): clips leave it out of `object_poses`, so `Clip.motions` treats it as unknown.
Room, textures, camera paths and lights are the procedural world's (same samplers).
Everything is a pure function of (seed, family, config).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from data_pipeline.synthetic.cameras import sample_view
from data_pipeline.synthetic.config import PHYSICS_FAMILIES, SyntheticConfig
from data_pipeline.synthetic.deformable import Cloth, make_cloth
from data_pipeline.synthetic.physics import ClothSpec, RigidBody, cloth_rest_vertices, simulate
from data_pipeline.synthetic.placement import free_spot, resting_pose
from data_pipeline.synthetic.scene import SyntheticScene, _room, vertex_coloured

FAMILIES = PHYSICS_FAMILIES
FRAME_DT = 1.0 / 20.0  # seconds between frames (objects move at most ~0.15 m per frame)
TIMESTEP = 0.002  # MuJoCo integration step
CLOTH_GRID = 11  # simulated vertices per side
CAMERA_ZOOM = 0.7  # camera paths are the procedural ones, pulled towards the scene centre


@dataclasses.dataclass
class SimulatedObject:
  """A rigid object whose world pose per frame comes from the simulation (SceneObject's API)."""

  label: int
  shape: str
  mesh: trimesh.Trimesh  # object frame, vertex colours set
  poses: np.ndarray  # (T, 4, 4) world-from-object

  def pose(self, t: float) -> np.ndarray:
    return self.poses[int(t)].copy()


@dataclasses.dataclass
class PhysicsScene(SyntheticScene):
  family: str = ""
  driven: tuple[int, ...] = ()  # labels whose motion a task would give (the pushed / grasped one)
  cloth: Cloth | None = None  # the deformable object (not in `objects`: it has no SE(3))

  def world_meshes(self, t: int) -> list[tuple[int, trimesh.Trimesh]]:
    out = super().world_meshes(t)
    if self.cloth is not None:
      out.append((self.cloth.label, self.cloth.mesh(t)))
    return out


def _rigid(
  rng: np.random.Generator, shape: str, scale: float, patterns: tuple[str, ...]
) -> tuple[trimesh.Trimesh, tuple[float, ...]]:
  """(coloured render mesh in the body frame, MuJoCo geom size) of one primitive."""
  s = scale
  if shape == "box":
    half = rng.uniform(0.5, 1.0, size=3) * s
    mesh, size = trimesh.creation.box(extents=2 * half), tuple(half)
  elif shape == "sphere":
    mesh, size = trimesh.creation.icosphere(subdivisions=3, radius=s), (s,)
  elif shape == "cylinder":
    r, hl = s * rng.uniform(0.5, 1.0), s * rng.uniform(0.6, 1.2)
    mesh, size = trimesh.creation.cylinder(radius=r, height=2 * hl, sections=48), (r, hl)
  elif shape == "capsule":
    r, hl = s * 0.5, s * rng.uniform(0.4, 0.9)
    mesh, size = trimesh.creation.capsule(radius=r, height=2 * hl, count=[24, 24]), (r, hl)
  else:
    raise ValueError(f"unknown shape {shape!r}")
  return vertex_coloured(rng, mesh, patterns), size


def _yaw(angle: float) -> np.ndarray:
  return trimesh.transformations.rotation_matrix(angle, [0, 0, 1])[:3, :3]


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
  q = rng.normal(size=4)
  return trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))[:3, :3]


def _count(rng, cfg: SyntheticConfig, lo: int, hi: int) -> int:
  lo, hi = max(lo, cfg.min_objects), min(hi, cfg.max_objects)
  return int(rng.integers(lo, max(lo, hi) + 1))


def _collision(rng, cfg):
  n = _count(rng, cfg, 2, 5)
  shapes = ["sphere" if rng.uniform() < 0.5 else "box"] + [
    ("box", "cylinder", "sphere", "capsule")[rng.integers(4)] for _ in range(n - 1)
  ]
  meshes = [_rigid(rng, s, rng.uniform(0.25, 0.4), cfg.patterns) for s in shapes]
  bodies, footprints = [None] * n, []
  for i in range(1, n):  # the struck cluster, upright on the floor
    mesh, size = meshes[i]
    radius = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
    xy = free_spot(rng, footprints, radius, 0.8)
    footprints.append((xy, radius))
    bodies[i] = RigidBody(f"body{i + 1}", shapes[i], size, resting_pose(mesh, _yaw(rng.uniform(0, 2 * np.pi)), xy))
  mesh, size = meshes[0]
  radius = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
  target_xy, target_r = footprints[int(rng.integers(len(footprints)))]
  for _ in range(100):  # a start clear of everything, a short run-up from the target
    heading = rng.uniform(0, 2 * np.pi)
    d = np.array([np.cos(heading), np.sin(heading)])
    xy = target_xy + d * (radius + target_r + rng.uniform(0.05, 0.25))
    if all(np.linalg.norm(xy - c) > radius + r + 0.02 for c, r in footprints):
      break
  speed = rng.uniform(1.8, 3.0)
  velocity = np.concatenate([-d * speed, [0.0], rng.normal(scale=1.0, size=3)])
  bodies[0] = RigidBody(  # low friction: it slides (or rolls) into the cluster within a few frames
    "body1", shapes[0], size, resting_pose(mesh, _yaw(heading), xy), velocity0=velocity, friction=0.3, priority=1
  )
  return shapes, meshes, bodies, None, {"warmup_frames": 0}, (1,)


def _drop(rng, cfg):
  n = _count(rng, cfg, 2, 6)
  shapes = [("box", "cylinder", "sphere", "capsule")[rng.integers(4)] for _ in range(n)]
  meshes = [_rigid(rng, s, rng.uniform(0.22, 0.36), cfg.patterns) for s in shapes]
  bodies, placed = [], []  # placed: (xy, bounding radius, top height at the start)
  for i, (mesh, size) in enumerate(meshes):
    R = _random_rotation(rng) if rng.uniform() < 0.7 else _yaw(rng.uniform(0, 2 * np.pi))
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    if placed and rng.uniform() < 0.5:  # dropped onto an earlier object: a stack
      below = placed[int(rng.integers(len(placed)))]
      xy = below[0] + rng.normal(scale=0.08, size=2)
      lift = below[2] + rng.uniform(0.02, 0.15)
    else:  # onto the floor, from a low height (it lands within a few frames)
      xy = free_spot(rng, [(p[0], p[1]) for p in placed], radius, 0.7)
      lift = rng.uniform(0.05, 0.35)
    pose = resting_pose(mesh, R, xy, lift=lift)
    spin = np.concatenate([np.zeros(3), rng.normal(scale=2.0, size=3)])
    bodies.append(RigidBody(f"body{i + 1}", shapes[i], size, pose, velocity0=spin))
    placed.append((xy, radius, lift + float(np.ptp((mesh.vertices @ R.T)[:, 2]))))
  return shapes, meshes, bodies, None, {"warmup_frames": 0}, ()


class _AgentController:
  """Each agent chases its own piecewise-constant random planar velocity and turn rate."""

  def __init__(self, seed: int, n: int, frames: int):
    rng = np.random.default_rng(seed)
    self.switch = rng.integers(2, 5, size=n)  # frames between new intents
    self.speed = rng.uniform(0.4, 1.4, size=(n, frames + 1))
    self.heading = rng.uniform(0, 2 * np.pi, size=(n, frames + 1))
    self.turn = rng.normal(scale=2.0, size=(n, frames + 1))
    self.body_ids = None

  def __call__(self, frame, model, data):
    if self.body_ids is None:
      self.body_ids = [model.body(f"body{i + 1}").id for i in range(len(self.switch))]
    f = max(frame, 0)
    for i, bid in enumerate(self.body_ids):
      k = f // self.switch[i]
      want = self.speed[i, k] * np.array([np.cos(self.heading[i, k]), np.sin(self.heading[i, k])])
      dof = model.jnt_dofadr[model.body_jntadr[bid]]
      mass = model.body_subtreemass[bid]
      force = 25.0 * mass * (want - data.qvel[dof : dof + 2])  # beats floor friction (0.6 m g) from rest
      torque = 0.5 * mass * (self.turn[i, k] - data.cvel[bid][2])
      data.xfrc_applied[bid] = [force[0], force[1], 0.0, 0.0, 0.0, torque]


def _agents(rng, cfg):
  n = _count(rng, cfg, 2, 5)
  shapes = [("box", "cylinder", "sphere")[rng.integers(3)] for _ in range(n)]
  meshes = [_rigid(rng, s, rng.uniform(0.22, 0.38), cfg.patterns) for s in shapes]
  bodies, footprints = [], []
  for i, (mesh, size) in enumerate(meshes):
    radius = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
    xy = free_spot(rng, footprints, radius, 1.0)
    footprints.append((xy, radius))
    bodies.append(RigidBody(f"body{i + 1}", shapes[i], size, resting_pose(mesh, _yaw(rng.uniform(0, 2 * np.pi)), xy)))
  controller = _AgentController(int(rng.integers(2**31)), n, cfg.frames)
  return shapes, meshes, bodies, None, {"warmup_frames": 0, "controller": controller}, (1,)


class _GraspPath:
  """Moves the grasp's mocap body: lift by `lift` and drag by `drag` (3,) over the clip."""

  def __init__(self, start: np.ndarray, lift: float, drag: np.ndarray, frames: int):
    self.start, self.lift, self.drag, self.frames = start, lift, drag, frames

  def __call__(self, frame, model, data):
    s = np.clip((frame + 1) / max(self.frames - 1, 1), 0.0, 1.0)
    ease = 0.5 - 0.5 * np.cos(np.pi * s)
    data.mocap_pos[0] = self.start + np.array([0.0, 0.0, self.lift * np.sin(0.5 * np.pi * s)]) + self.drag * ease


def _deformable(rng, cfg):
  n = _count(rng, cfg, 1, 3) - 1  # rigid objects besides the cloth (possibly none)
  shapes, meshes, bodies, footprints = [], [], [], []
  drape = rng.uniform() < 0.5
  spacing = rng.uniform(0.1, 0.13)
  cloth_half = spacing * (CLOTH_GRID - 1) / 2
  base = 0.02
  if drape:  # a box under the cloth's centre
    mesh, size = _rigid(rng, "box", rng.uniform(0.2, 0.3), cfg.patterns)
    shapes.append("box")
    meshes.append((mesh, size))
    bodies.append(RigidBody("body1", "box", size, resting_pose(mesh, _yaw(rng.uniform(0, 2 * np.pi)), (0.0, 0.0))))
    base = float(np.ptp(mesh.vertices[:, 2])) + 0.03
    footprints.append((np.zeros(2), 0.1))
  for _ in range(n):
    shape = ("box", "cylinder", "sphere")[rng.integers(3)]
    mesh, size = _rigid(rng, shape, rng.uniform(0.2, 0.32), cfg.patterns)
    radius = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
    heading = rng.uniform(0, 2 * np.pi)
    xy = (cloth_half + radius + rng.uniform(0.05, 0.4)) * np.array([np.cos(heading), np.sin(heading)])
    shapes.append(shape)
    meshes.append((mesh, size))
    bodies.append(RigidBody(f"body{len(bodies) + 1}", shape, size, resting_pose(mesh, _yaw(heading), xy)))
  c = CLOTH_GRID
  edge = [0, c - 1, c * (c - 1), c * c - 1, c // 2, c * (c // 2)]  # corners and edge midpoints
  grasp = int(edge[rng.integers(len(edge))])
  cloth = ClothSpec("cloth", c, spacing, np.array([0.0, 0.0, base]), yaw=rng.uniform(0, 2 * np.pi), grasp_vertex=grasp)
  start = cloth_rest_vertices(cloth)[grasp]
  heading = rng.uniform(0, 2 * np.pi)
  drag = rng.uniform(0.15, 0.45) * np.array([np.cos(heading), np.sin(heading), 0.0])
  warmup = 8 if drape else 2  # let the cloth settle (drape) before the clip starts
  path = _GraspPath(start, rng.uniform(0.25, 0.55), drag, cfg.frames)

  def controller(frame, model, data):
    if frame < 0:  # hold the grasp still while the cloth settles
      data.mocap_pos[0] = start
    else:
      path(frame, model, data)

  return shapes, meshes, bodies, cloth, {"warmup_frames": warmup, "controller": controller}, (len(bodies) + 1,)


_SAMPLERS = {"collision": _collision, "drop": _drop, "agents": _agents, "deformable": _deformable}


def sample_physics_scene(seed: int, family: str, cfg: SyntheticConfig = SyntheticConfig()) -> PhysicsScene:
  """The scene of clip `seed` in `family`, simulated: deterministic in (seed, family, cfg)."""
  if family not in _SAMPLERS:
    raise ValueError(f"unknown physics family {family!r}; known: {FAMILIES}")
  rng = np.random.default_rng([seed, FAMILIES.index(family) + 1])
  room = _room(rng, cfg.patterns)
  verts = np.concatenate([s.mesh.vertices for s in room])
  half, height = float(verts[:, 0].max()), float(verts[:, 2].max())
  shapes, meshes, bodies, cloth_spec, sim_kw, driven = _SAMPLERS[family](rng, cfg)
  result = simulate(
    bodies,
    frames=cfg.frames,
    frame_dt=FRAME_DT,
    room_half=half,
    room_height=height,
    cloth=cloth_spec,
    timestep=TIMESTEP,
    **sim_kw,
  )
  objects = [SimulatedObject(i + 1, shapes[i], meshes[i][0], result.body_poses[:, i]) for i in range(len(bodies))]
  cloth = None
  if cloth_spec is not None:
    cloth = make_cloth(
      rng,
      len(bodies) + 1,
      result.cloth_vertices,
      cloth_spec.count,
      grasp_vertex=cloth_spec.grasp_vertex,
      grasp_targets=result.grasp_targets,
    )
  return PhysicsScene(
    seed=seed,
    config=cfg,
    room=room,
    objects=objects,
    **sample_view(rng, cfg, zoom=CAMERA_ZOOM),
    family=family,
    driven=tuple(int(d) for d in driven),
    cloth=cloth,
  )
