"""Render a SyntheticScene headless with pyrender: RGB, z-depth and labels.

RGB is anti-aliased by supersampling (`SyntheticConfig.supersample` = s): rendered at s x the
size and box-filtered, as a camera integrates light over each pixel's area. Depth and labels
stay point samples at the pixel centres (one render at the output size), so they remain exact
for flow, Gamma and covisibility; a label or depth is never a blend of two surfaces.

Cameras are OpenCV world-from-camera; pyrender wants OpenGL axes, so the pose is
converted here and only here (docs/design.md §3). pyrender's IntrinsicsCamera puts integer
coordinates on pixel edges, hence cx + 0.5, cy + 0.5.
"""

from __future__ import annotations

import numpy as np

from data_pipeline.synthetic.scene import SyntheticScene
from geometry.gl import offscreen_renderer, pyrender

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def _primitive_from_arrays(mesh, material=None, texture=None) -> pyrender.Mesh:
  """pyrender.Mesh built straight from arrays (Mesh.from_trimesh is slow, docs/design.md §5)."""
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


class _GLScene:
  """One pyrender scene of a SyntheticScene, seen by an intrinsics camera at `scale` x the size."""

  def __init__(self, scene: SyntheticScene, scale: int):
    cfg, K = scene.config, scene.K
    self.gl = pyrender.Scene(ambient_light=np.full(3, 0.35), bg_color=np.zeros(4))
    self.seg_map = {}
    for surface in scene.room:
      node = self.gl.add(_primitive_from_arrays(surface.mesh, texture=surface.texture))
      self.seg_map[node] = np.zeros(3)
    self.object_nodes = []
    for obj in scene.objects:
      node = self.gl.add(_primitive_from_arrays(obj.mesh), pose=obj.pose(0))
      self.object_nodes.append(node)
      # SEG colours encode the label in the red channel (labels <= 255).
      self.seg_map[node] = np.array([obj.label, 0, 0], dtype=np.float64)
    # Pixel j at `scale` spans [scale*j, scale*j + scale) of the finer grid, and pyrender
    # counts from pixel edges: cx' + 0.5 = scale * (cx + 0.5) (scale 1: the usual cx + 0.5).
    camera = pyrender.IntrinsicsCamera(
      fx=K[0, 0] * scale,
      fy=K[1, 1] * scale,
      cx=(K[0, 2] + 0.5) * scale,
      cy=(K[1, 2] + 0.5) * scale,
      znear=cfg.znear,
      zfar=cfg.zfar,
    )
    self.camera_node = self.gl.add(camera, pose=np.eye(4))
    self.gl.add(pyrender.DirectionalLight(intensity=scene.light_intensity), pose=_light_pose(scene.light_direction))
    self.gl.add(pyrender.PointLight(intensity=6.0), pose=_translation([0.0, 0.0, 2.6]))
    # pyrender binds meshes to one GL context, so each scene has its own renderer size.
    self.renderer = offscreen_renderer(cfg.size * scale, cfg.size * scale)

  def pose_frame(self, scene: SyntheticScene, t: int) -> None:
    for obj, node in zip(scene.objects, self.object_nodes):
      self.gl.set_pose(node, obj.pose(t))
    self.gl.set_pose(self.camera_node, scene.camera_poses[t] @ OPENCV_TO_OPENGL)


class SceneRenderer:
  """Holds the pyrender scene(s) of one SyntheticScene; renders any of its frames."""

  def __init__(self, scene: SyntheticScene):
    self.scene = scene
    self.size = scene.config.size
    self.supersample = int(scene.config.supersample)
    self.exact = _GLScene(scene, 1)
    self.colour = _GLScene(scene, self.supersample) if self.supersample > 1 else None

  def render(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb float32 [0,1] (H,W,3), z-depth float32 (H,W), labels int32 (H,W)) at frame t."""
    ex = self.exact
    ex.pose_frame(self.scene, t)
    seg, _ = ex.renderer.render(ex.gl, flags=pyrender.RenderFlags.SEG, seg_node_map=ex.seg_map)
    if self.colour is None:
      colour, depth = ex.renderer.render(ex.gl)
      rgb = colour.astype(np.float32) / 255.0
    else:
      depth = ex.renderer.render(ex.gl, flags=pyrender.RenderFlags.DEPTH_ONLY)
      self.colour.pose_frame(self.scene, t)
      colour, _ = self.colour.renderer.render(self.colour.gl)
      s, n = self.supersample, self.size
      rgb = colour.astype(np.float32).reshape(n, s, n, s, 3).mean(axis=(1, 3)) / 255.0
    return rgb, depth.astype(np.float32), seg[..., 0].astype(np.int32)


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
