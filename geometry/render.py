"""First-hit rendering of labelled triangle meshes with pyrender (back faces culled).

Every mesh carries an integer code; one SEG pass returns, per pixel, the code of the first
front face hit and its z-depth. Meshes are drawn in the items' order, so where two are hit at
the same depth the earlier item's code is returned, every run (gl.DrawOrderNode). SEG mode disables MSAA, so codes never blend at edges.
Primitives are built straight from arrays (Mesh.from_trimesh is ~100x slower) and the
process keeps one offscreen renderer per image size.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry.camera import OPENCV_TO_OPENGL
from geometry.gl import DrawOrderNode, offscreen_renderer, pyrender

NO_HIT = -1
MAX_CODE = (1 << 24) - 2


@dataclasses.dataclass
class RenderItem:
  vertices: np.ndarray  # (V, 3) world
  faces: np.ndarray  # (F, 3) int, front faces counter-clockwise seen from the front
  code: int  # 0 .. MAX_CODE, returned where this mesh is the first hit


def render_first_hit(
  items: list[RenderItem], K: np.ndarray, pose: np.ndarray, shape: tuple[int, int], znear: float, zfar: float
) -> tuple[np.ndarray, np.ndarray]:
  """((H, W) int32 code or NO_HIT, (H, W) float32 z-depth, 0 where nothing was hit)."""
  h, w = shape
  # Render in the camera's local frame: vertices relative to the camera centre (in float64,
  # before the float32 the GPU path takes), so world coordinates far from the origin (poses
  # translated by 1e6) lose no precision. z-depth is unchanged by the shift.
  origin = np.asarray(pose, np.float64)[:3, 3]
  local_pose = np.array(pose, np.float64)
  local_pose[:3, 3] = 0.0
  scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[0, 0, 0])
  seg_map = {}
  for item in items:
    if len(item.faces) == 0:
      continue
    if not 0 <= item.code <= MAX_CODE:
      raise ValueError(f"render code {item.code} out of range")
    prim = pyrender.Primitive(
      positions=(np.asarray(item.vertices, np.float64) - origin).astype(np.float32),
      indices=np.asarray(item.faces, np.uint32),
      mode=pyrender.constants.GLTF.TRIANGLES,
    )
    node = DrawOrderNode(len(seg_map), mesh=pyrender.Mesh([prim]))  # ties: the earlier item wins
    scene.add_node(node)
    c = item.code + 1  # colour 0 is "no hit"
    seg_map[node] = np.array([(c >> 16) & 255, (c >> 8) & 255, c & 255], dtype=np.float64)
  # pyrender's intrinsics treat pixel edges as integers; ours put pixel centres there.
  cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=znear, zfar=zfar)
  scene.add(cam, pose=local_pose @ OPENCV_TO_OPENGL)
  renderer = offscreen_renderer(w, h)
  colour, depth = renderer.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg_map)
  colour = colour.astype(np.int32)
  code = ((colour[..., 0] << 16) | (colour[..., 1] << 8) | colour[..., 2]) - 1
  depth = np.asarray(depth, np.float32)
  code[depth <= 0] = NO_HIT
  return code, np.where(code == NO_HIT, np.float32(0), depth)
