"""What a simulated PhysicsScene adds to generate_clip: the cloth's render, flow and meta.

Rendering is render.py's SceneRenderer (rigid objects follow their simulated poses); a
cloth adds one draw call whose mesh is replaced every frame. Flow is exact: rigid pixels
move by their object's SE(3) (as in the procedural world), cloth pixels by the simulated
vertex motion (deformable.cloth_moved_points), with the same validity test.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.synthetic.deformable import cloth_moved_points
from data_pipeline.synthetic.families import FRAME_DT, TIMESTEP, PhysicsScene
from data_pipeline.synthetic.flow import backproject, flow_from_moved_points, pixel_grid
from data_pipeline.synthetic.render import SceneRenderer, _primitive_from_arrays


class PhysicsRenderer(SceneRenderer):
  """SceneRenderer plus the cloth: a mesh that changes every frame, redrawn in each GL scene
  the renderer keeps (the exact one for depth and labels, the supersampled one for colour)."""

  def __init__(self, scene: PhysicsScene):
    super().__init__(scene)
    self._cloth_nodes: dict[int, object] = {}

  def _gl_scenes(self):
    return [g for g in (getattr(self, "exact", None), getattr(self, "colour", None)) if g is not None]

  def render(self, t: int):
    cloth = self.scene.cloth
    if cloth is not None:
      mesh = cloth.mesh(t)
      for k, g in enumerate(self._gl_scenes()):
        old = self._cloth_nodes.pop(k, None)
        if old is not None:
          g.gl.remove_node(old)
          g.seg_map.pop(old, None)
        node = g.gl.add(_primitive_from_arrays(mesh))  # one pyrender mesh per GL context
        g.seg_map[node] = np.array([cloth.label, 0, 0], dtype=np.float64)
        self._cloth_nodes[k] = node
    return super().render(t)


def clip_motions(scene: PhysicsScene, t0: int, t1: int) -> dict[int, np.ndarray]:
  """{label: world SE(3) t0 -> t1} of the background and every rigid object (not the cloth)."""
  out = {0: np.eye(4)}
  for o in scene.objects:
    out[o.label] = o.pose(t1) @ np.linalg.inv(o.pose(t0))
  return out


def physics_flow(scene: PhysicsScene, t: int, depth, seg):
  """(flow (H, W, 2), valid (H, W)) from frame t to t + 1 of rendered depth/labels (T, H, W)."""
  K, pose0, pose1 = scene.K, scene.camera_poses[t], scene.camera_poses[t + 1]
  points = backproject(depth[t], K, pose0)
  moved = np.full_like(points, np.nan)
  for label, M in clip_motions(scene, t, t + 1).items():
    m = seg[t] == label
    moved[m] = points[m] @ M[:3, :3].T + M[:3, 3]
  if scene.cloth is not None:
    rows, cols = np.nonzero(seg[t] == scene.cloth.label)
    pix = pixel_grid(*depth[t].shape)[rows, cols]
    directions = (pix @ np.linalg.inv(K).T) @ pose0[:3, :3].T
    origins = np.broadcast_to(pose0[:3, 3], directions.shape)
    moved[rows, cols] = cloth_moved_points(scene.cloth, t, origins, directions)
  return flow_from_moved_points(moved, depth[t], seg[t], depth[t + 1], seg[t + 1], K, pose1)


def physics_meta(scene: PhysicsScene, name: str | None) -> dict:
  family, labels = scene.family, scene.labels
  meta = {
    "name": name or f"{family}_{scene.seed:06d}",
    "source": "synthetic",
    "family": family,
    "seed": int(scene.seed),
    "trajectory": scene.trajectory,
    "shapes": [o.shape for o in scene.objects],
    "driven": list(scene.driven),  # labels whose motion a task gives (pushed / grasped / our agent)
    "deformable": [] if scene.cloth is None else [int(scene.cloth.label)],  # no SE(3): not in object_poses
    "physics": {"engine": "mujoco", "frame_dt": FRAME_DT, "timestep": TIMESTEP},
  }
  if family == "agents":
    meta["agents"] = [int(label) for label in labels]
  if scene.cloth is not None and scene.cloth.grasp_points is not None:
    meta["grasp"] = {
      "label": int(scene.cloth.label),
      "vertex": int(scene.cloth.grasp_vertex),
      "points": np.round(scene.cloth.grasp_points, 6).tolist(),  # (T, 3) world, per frame
    }
  return meta


__all__ = ["PhysicsRenderer", "clip_motions", "physics_flow", "physics_meta"]
