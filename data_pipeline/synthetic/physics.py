"""MuJoCo dynamics for the physics clip families: rigid bodies in a walled room, flex cloth.

The world is the synthetic room (z up, floor at z = 0, walls at +-half): MuJoCo simulates
it, pyrender still draws it (render.py), so every clip keeps exact depth, labels and flow.
Collision shapes are the render shapes' own primitives (box, sphere, cylinder, capsule with
the same dimensions), so what touches in the simulation touches in the picture.

A `RigidBody` is one free body; a `ClothSpec` one flexcomp grid, optionally grasped: a
mocap body tied to one vertex by a `connect` equality, moved on a path by the caller.
`simulate` steps the model between frames and records, per frame, each body's world pose
and each cloth vertex's world position; `controller(frame, data)` may set forces
(`data.xfrc_applied`) or mocap targets before each frame's steps. Pure function of its input.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import mujoco
import numpy as np

PRIMITIVES = ("box", "sphere", "cylinder", "capsule")


@dataclasses.dataclass
class RigidBody:
  name: str
  shape: str  # one of PRIMITIVES
  size: tuple[float, ...]  # MuJoCo geom size: box half-extents, sphere (r,), cylinder/capsule (r, half-length)
  pose0: np.ndarray  # (4, 4) world-from-body at frame 0
  velocity0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))  # (vx, vy, vz, wx, wy, wz) world
  density: float = 500.0
  friction: float = 0.6
  priority: int = 0  # MuJoCo's contact priority: the higher geom's friction wins (else the max of both)


@dataclasses.dataclass
class ClothSpec:
  name: str
  count: int  # vertices per side (count x count grid)
  spacing: float  # rest distance between neighbouring vertices
  centre: np.ndarray  # (3,) world position of the grid centre at rest (the grid lies in z = const)
  yaw: float = 0.0  # radians about world z
  mass: float = 0.3
  grasp_vertex: int | None = None  # the vertex a mocap body holds (None: not grasped)


@dataclasses.dataclass
class PhysicsResult:
  body_poses: np.ndarray  # (T, B, 4, 4) world-from-body per frame, bodies in input order
  cloth_vertices: np.ndarray | None  # (T, V, 3) world positions (None without cloth)
  cloth_faces: np.ndarray | None  # (F, 3) int triangles of the cloth grid
  grasp_targets: np.ndarray | None  # (T, 3) the mocap target per frame (None when not grasped)


def _vec(v) -> str:
  return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _quat(R: np.ndarray) -> np.ndarray:
  q = np.zeros(4)
  mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
  return q


def model_xml(
  bodies: list[RigidBody], room_half: float, room_height: float, cloth: ClothSpec | None, timestep: float
) -> str:
  """The MJCF of one scene: floor, four walls and a ceiling (the room bounds everything)."""
  h, z, t = room_half, room_height, 0.1
  walls = [
    f'<geom type="box" size="{t} {h} {z / 2}" pos="{h + t} 0 {z / 2}"/>',
    f'<geom type="box" size="{t} {h} {z / 2}" pos="{-h - t} 0 {z / 2}"/>',
    f'<geom type="box" size="{h} {t} {z / 2}" pos="0 {h + t} {z / 2}"/>',
    f'<geom type="box" size="{h} {t} {z / 2}" pos="0 {-h - t} {z / 2}"/>',
    f'<geom type="box" size="{h} {h} {t}" pos="0 0 {z + t}"/>',
  ]
  parts = [f'<geom type="plane" size="{h} {h} 0.1" friction="0.8 0.005 0.0001"/>', *walls]
  for b in bodies:
    if b.shape not in PRIMITIVES:
      raise ValueError(f"body {b.name}: shape {b.shape!r} is not one of {PRIMITIVES}")
    parts.append(
      f'<body name="{b.name}" pos="{_vec(b.pose0[:3, 3])}" quat="{_vec(_quat(b.pose0[:3, :3]))}">'
      f'<freejoint/><geom type="{b.shape}" size="{_vec(b.size)}" density="{b.density}" '
      f'friction="{b.friction} 0.005 0.0001" priority="{b.priority}"/></body>'
    )
  equality = ""
  if cloth is not None:
    if cloth.grasp_vertex is not None:
      vertex = cloth_rest_vertices(cloth)[cloth.grasp_vertex]
      parts.append(f'<body name="{cloth.name}_grasp" mocap="true" pos="{_vec(vertex)}"/>')
      equality = (
        f'<equality><connect body1="{cloth.name}_grasp" body2="{cloth.name}_{cloth.grasp_vertex}" '
        f'anchor="0 0 0" solref="0.005 1"/></equality>'
      )
    parts.append(
      f'<flexcomp name="{cloth.name}" type="grid" count="{cloth.count} {cloth.count} 1" '
      f'spacing="{cloth.spacing} {cloth.spacing} {cloth.spacing}" pos="{_vec(cloth.centre)}" '
      f'euler="0 0 {np.rad2deg(cloth.yaw):.9g}" radius="0.006" dim="2" mass="{cloth.mass}">'
      f'<edge equality="true" damping="0.02"/><contact selfcollide="none" condim="3" solref="0.01 1"/></flexcomp>'
    )
  return (
    f'<mujoco><compiler angle="degree"/><option timestep="{timestep}" gravity="0 0 -9.81"/>'
    f"<worldbody>{''.join(parts)}</worldbody>{equality}</mujoco>"
  )


def cloth_rest_vertices(cloth: ClothSpec) -> np.ndarray:
  """World positions of the grid's vertices at rest, in MuJoCo's flexcomp order (x-major)."""
  n = cloth.count
  offsets = (np.arange(n) - (n - 1) / 2) * cloth.spacing
  gx, gy = np.meshgrid(offsets, offsets, indexing="ij")
  local = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], axis=1)
  c, s = np.cos(cloth.yaw), np.sin(cloth.yaw)
  R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
  return local @ R.T + cloth.centre


def _pose(data: mujoco.MjData, body_id: int) -> np.ndarray:
  m = np.eye(4)
  quat = data.xquat[body_id] / np.linalg.norm(data.xquat[body_id])
  R = np.zeros(9)
  mujoco.mju_quat2Mat(R, quat)
  m[:3, :3] = R.reshape(3, 3)
  m[:3, 3] = data.xpos[body_id]
  return m


def simulate(
  bodies: list[RigidBody],
  *,
  frames: int,
  frame_dt: float,
  room_half: float,
  room_height: float,
  cloth: ClothSpec | None = None,
  timestep: float = 0.002,
  warmup_frames: int = 0,
  controller: Callable[[int, mujoco.MjModel, mujoco.MjData], None] | None = None,
) -> PhysicsResult:
  """Run the scene and record `frames` frames, `frame_dt` seconds apart (after a warm-up).

  controller(frame, model, data) runs before the steps from frame `frame` to `frame + 1`
  (frame < 0 during the warm-up); it may set `data.xfrc_applied` or `data.mocap_pos`.
  """
  if frames < 1 or frame_dt <= 0 or timestep <= 0:
    raise ValueError(f"need frames >= 1, frame_dt > 0, timestep > 0; got {frames}, {frame_dt}, {timestep}")
  model = mujoco.MjModel.from_xml_string(model_xml(bodies, room_half, room_height, cloth, timestep))
  data = mujoco.MjData(model)
  ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b.name) for b in bodies]
  for b, bid in zip(bodies, ids):
    dof = model.jnt_dofadr[model.body_jntadr[bid]]
    # A free joint's velocity is (linear world, angular body-local); convert the given world spin.
    R = b.pose0[:3, :3]
    data.qvel[dof : dof + 3] = b.velocity0[:3]
    data.qvel[dof + 3 : dof + 6] = R.T @ b.velocity0[3:]
  mujoco.mj_forward(model, data)
  substeps = max(1, int(round(frame_dt / timestep)))
  poses, verts, targets = [], [], []
  for f in range(-warmup_frames, frames):
    if f >= 0:
      poses.append(np.stack([_pose(data, i) for i in ids]) if ids else np.zeros((0, 4, 4)))
      if cloth is not None:
        verts.append(data.flexvert_xpos.copy())
        if cloth.grasp_vertex is not None:
          targets.append(data.mocap_pos[0].copy())
    if f == frames - 1:
      break
    if controller is not None:
      controller(f, model, data)
    for _ in range(substeps):
      mujoco.mj_step(model, data)
  faces = None
  if cloth is not None:
    faces = model.flex_elem[: model.flex_elemnum[0] * 3].reshape(-1, 3).astype(np.int64)
  return PhysicsResult(
    body_poses=np.stack(poses),
    cloth_vertices=np.stack(verts) if cloth is not None else None,
    cloth_faces=faces,
    grasp_targets=np.stack(targets) if targets else None,
  )
