"""Render a SyntheticScene headless with pyrender: RGB + z-depth in one pass, labels in a SEG pass.

Cameras are OpenCV world-from-camera; pyrender wants OpenGL axes, so the pose is
converted here and only here (DESIGN.md §3). pyrender's IntrinsicsCamera puts integer
coordinates on pixel edges, hence cx + 0.5, cy + 0.5.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.synthetic.scene import SyntheticScene
from geometry.gl import offscreen_renderer, pyrender

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _primitive_from_arrays(mesh, material=None, texture=None) -> pyrender.Mesh:
  """pyrender.Mesh built straight from arrays (Mesh.from_trimesh is slow, DESIGN.md §5)."""
  kwargs = {}
  if texture is not None:
    tex = pyrender.Texture(source=texture, source_channels="RGB")
    material = pyrender.MetallicRoughnessMaterial(baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=0.9)
    kwargs["texcoord_0"] = np.asarray(mesh.visual.uv, dtype=np.float32)
  else:
    kwargs["color_0"] = np.asarray(mesh.visual.vertex_colors, dtype=np.float32) / 255.0
    material = material or pyrender.MetallicRoughnessMaterial(metallicFactor=0.0, roughnessFactor=0.7)
  prim = pyrender.Primitive(
    positions=np.asarray(mesh.vertices, dtype=np.float32),
    normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
    indices=np.asarray(mesh.faces, dtype=np.uint32),
    material=material,
    **kwargs,
  )
  return pyrender.Mesh([prim])


class SceneRenderer:
  """Holds the pyrender scene of one SyntheticScene; renders any of its frames."""

  def __init__(self, scene: SyntheticScene):
    cfg = scene.config
    self.scene = scene
    self.size = cfg.size
    self.gl_scene = pyrender.Scene(ambient_light=np.full(3, 0.35), bg_color=np.zeros(4))
    self.seg_map = {}
    for surface in scene.room:
      node = self.gl_scene.add(_primitive_from_arrays(surface.mesh, texture=surface.texture))
      self.seg_map[node] = np.zeros(3)
    self.object_nodes = []
    for obj in scene.objects:
      node = self.gl_scene.add(_primitive_from_arrays(obj.mesh), pose=obj.pose(0))
      self.object_nodes.append(node)
      # SEG colours encode the label in the red channel (labels <= 255).
      self.seg_map[node] = np.array([obj.label, 0, 0], dtype=np.float64)
    K = scene.K
    camera = pyrender.IntrinsicsCamera(
      fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=cfg.znear, zfar=cfg.zfar
    )
    self.camera_node = self.gl_scene.add(camera, pose=np.eye(4))
    sun_pose = _light_pose(scene.light_direction)
    self.gl_scene.add(pyrender.DirectionalLight(intensity=scene.light_intensity), pose=sun_pose)
    self.gl_scene.add(pyrender.PointLight(intensity=6.0), pose=_translation([0.0, 0.0, 2.6]))
    self.renderer = offscreen_renderer(self.size, self.size)

  def render(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb float32 [0,1] (H,W,3), z-depth float32 (H,W), labels int32 (H,W)) at frame t."""
    for obj, node in zip(self.scene.objects, self.object_nodes):
      self.gl_scene.set_pose(node, obj.pose(t))
    self.gl_scene.set_pose(self.camera_node, self.scene.camera_poses[t] @ OPENCV_TO_OPENGL)
    colour, depth = self.renderer.render(self.gl_scene)
    seg, _ = self.renderer.render(self.gl_scene, flags=pyrender.RenderFlags.SEG, seg_node_map=self.seg_map)
    return (colour.astype(np.float32) / 255.0, depth.astype(np.float32), seg[..., 0].astype(np.int32))


def _translation(xyz) -> np.ndarray:
  m = np.eye(4)
  m[:3, 3] = xyz
  return m


def _light_pose(direction: np.ndarray) -> np.ndarray:
  """A pose whose -z axis (pyrender's light direction) points along `direction`."""
  z = -direction / np.linalg.norm(direction)
  x = np.cross([0.0, 1.0, 0.0], z)
  if np.linalg.norm(x) < 1e-6:
    x = np.array([1.0, 0.0, 0.0])
  x /= np.linalg.norm(x)
  m = np.eye(4)
  m[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
  return m
