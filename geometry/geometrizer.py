"""Gamma: sparse target depth and flow from one depth map, a target camera and object motions.

    cond = geometrize(depth, K, pose, target_pose, seg=None, motions=None)

Per object (label), a surface mesh of its pixels (grazing triangles dropped) and an
undersurface (boundary of unobserved space) from a frustum-aligned occupancy volume carved
with depth + epsilon. Each object's pair is moved by its SE(3) and the composite is rendered
from the target camera with back faces culled: depth is valid where the first hit is the
surface of an object of known motion. Flow moves each back-projected source point by its
own object's motion and re-projects it. See docs/design.md §3 and §5.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry import frustum_mesh, frustum_volume, validation
from geometry.camera import backproject
from geometry.colour import ColourView, render_colour
from geometry.conditioning import (
  BACKGROUND,
  Conditioning,
  ObjectGeometry,
  motion_of,
  render_beyond_hidden,
  render_sparse_depth,
  reproject_flow,
)
from geometry.surface import surface_meshes


@dataclasses.dataclass(frozen=True)
class GeometryFields:
  """The parameters Gamma (GeometrizerConfig) and mu (memory.MemoryConfig) share: how deep
  the carve reaches, which surface triangles are kept and how deep an object's hidden slab is."""

  epsilon: float = 0.03  # carve to depth + epsilon: the undersurface lies this far behind
  max_angle_deg: float = 80.0  # keep surface triangles facing the camera within this angle
  # An object's hidden slab is extent_scale x the largest side of its visible points'
  # bounding box deep (at least min_extent): deep enough to hold its unseen back.
  extent_scale: float = 1.5
  min_extent: float = 0.1

  def __post_init__(self):
    validation.check_positive("epsilon", self.epsilon)
    validation.check_positive("extent_scale", self.extent_scale)
    validation.check_positive("min_extent", self.min_extent)
    if not 0 < self.max_angle_deg < 90:
      raise ValueError(f"max_angle_deg must be in (0, 90), got {self.max_angle_deg}")

  def geometry_fields(self) -> dict:
    """The shared fields as keyword arguments (for the other config)."""
    return {f.name: getattr(self, f.name) for f in dataclasses.fields(GeometryFields)}


@dataclasses.dataclass(frozen=True)
class GeometrizerConfig(GeometryFields):
  # "mesh": the closed-form level set (frustum_mesh.py, default, fast); "marching_cubes":
  # marching cubes on the frustum-aligned occupancy volume (frustum_volume.py, reference).
  undersurface: str = "mesh"
  # Hidden space an object carries when it moves: "slab" (the space behind its own pixels,
  # docs/design.md §5) or "copy" (the paper read literally: the whole scene's hidden
  # volume; a moved object then hides much of the visible scene; kept for comparison).
  object_hidden: str = "slab"

  def __post_init__(self):
    super().__post_init__()
    if self.object_hidden not in ("slab", "copy"):
      raise ValueError(f"object_hidden must be 'slab' or 'copy', got {self.object_hidden!r}")
    if self.undersurface not in ("mesh", "marching_cubes"):
      raise ValueError(f"undersurface must be 'mesh' or 'marching_cubes', got {self.undersurface!r}")


def object_extent(points: np.ndarray, cfg: GeometrizerConfig) -> float:
  """Plausible depth of an object from its visible (N, 3) points."""
  if len(points) == 0:
    return cfg.min_extent
  return max(cfg.min_extent, cfg.extent_scale * float(np.ptp(points, axis=0).max()))


class FrameGeometry:
  """One validated frame's per-label geometry (world coordinates), built once for any motions:
  the surfaces and the background's undersurface when made, an object's hidden slab the first
  time some motions move it apart from the background. `points`: the back-projection of
  `depth`, if the caller already has it."""

  def __init__(self, depth, valid, seg, K, pose, cfg: GeometrizerConfig, points: np.ndarray | None = None):
    self.depth, self.valid, self.seg, self.K, self.pose, self.cfg = depth, valid, seg, K, pose, cfg
    self.builder = frustum_mesh if cfg.undersurface == "mesh" else frustum_volume
    points = backproject(depth, K, pose) if points is None else points
    self.points = points.astype(np.float32)  # rendered as float32 anyway
    self.surfaces = surface_meshes(self.points, valid, seg, pose[:3, 3], cfg.max_angle_deg)
    self.labels = sorted(set(np.unique(seg[valid]).tolist()) | {BACKGROUND})
    self.background_opaque_back = None
    if self.builder is frustum_mesh:
      verts, faces, height = frustum_mesh.background_undersurface(depth, valid, K, pose, cfg.epsilon, True)
      self.background_under, self.background_opaque_back = (verts, faces), (verts, faces[height])
    else:
      self.background_under = self.builder.background_undersurface(depth, valid, K, pose, cfg.epsilon)
    self._slabs: dict[int, tuple[np.ndarray, np.ndarray]] = {}

  def _slab(self, label: int):
    if label not in self._slabs:
      mask = self.valid & (self.seg == label)
      extent = object_extent(self.points[mask], self.cfg)
      self._slabs[label] = self.builder.object_undersurface(
        self.depth, mask, self.K, self.pose, self.cfg.epsilon, extent
      )
    return self._slabs[label]

  def objects(self, motions) -> list[ObjectGeometry]:
    """Every label's (surface, undersurface) for these motions (validated; source -> target)."""
    background_motion = motion_of(BACKGROUND, motions)
    background_motion = np.eye(4) if background_motion is None else background_motion
    empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    out = []
    for label in self.labels:
      s = self.surfaces.get(label)
      surface = (s.vertices, s.faces) if s is not None else empty
      opaque_back = None
      if label == BACKGROUND:
        under, opaque_back = self.background_under, self.background_opaque_back
      else:
        motion = motion_of(label, motions)
        motion = np.eye(4) if motion is None else motion
        if np.allclose(motion, background_motion, atol=1e-9):
          under = empty  # moves with the background: its slab is inside the background's volume
        elif self.cfg.object_hidden == "copy":
          under = out[0].undersurface  # the background's (labels are sorted, 0 first)
        else:
          under = self._slab(label)
      out.append(ObjectGeometry(label, surface, under, opaque_back))
    return out


def frame_geometry(
  depth: np.ndarray,
  valid: np.ndarray,
  seg: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  motions,
  cfg: GeometrizerConfig,
  points: np.ndarray | None = None,
) -> list[ObjectGeometry]:
  """Every label's (surface, undersurface) in world coordinates, from one validated frame.
  `points`: the back-projection of `depth`, if the caller already has it."""
  return FrameGeometry(depth, valid, seg, K, pose, cfg, points).objects(motions)


# Sparse target RGB (geometry/colour.py): a target point takes the colour of the source
# triangle it projects into only if that triangle's depth there agrees with the point's
# within COLOUR_DEPTH_TOL x depth + epsilon (in Gamma it lies on that very triangle: the
# test only guards float rounding at triangle borders).
COLOUR_DEPTH_TOL = 0.02


def geometrize(
  depth,
  K,
  pose,
  target_pose,
  seg=None,
  motions=None,
  config: GeometrizerConfig | None = None,
  rgb=None,
  beyond_hidden: bool = False,
) -> Conditioning:
  """Gamma(D, K, P_src, P_tgt, {T_o}) -> Conditioning (flow, flow_valid, depth, depth_valid,
  and with `rgb` also rgb, rgb_valid).

  depth: (H, W) float z-depth, 0 or non-finite = no measurement. K: (3, 3). pose,
  target_pose: (4, 4) world-from-camera (OpenCV axes). seg: (H, W) int labels (None = all 0).
  motions: None (static) or {label: (4, 4) world-frame SE(3) source -> target}; a label
  missing from it has unknown motion (no flow, no depth where it is hit first).
  rgb: None or the source image (H, W, 3) float in [0, 1]; then cond.rgb is its colour on
  the target grid through the same surfaces and z-test as cond.depth, cond.rgb_valid
  (a subset of depth_valid) where that was found (geometry/colour.py). beyond_hidden (needs
  rgb): also cond.beyond, the coloured observed surface behind each pixel whose first hit
  is hidden space (geometry.conditioning.BeyondHidden).
  """
  [cond] = geometrize_targets(depth, K, pose, [(target_pose, motions)], seg, config, rgb, beyond_hidden=beyond_hidden)
  return cond


def geometrize_targets(
  depth,
  K,
  pose,
  targets,
  seg=None,
  config: GeometrizerConfig | None = None,
  rgb=None,
  flow: bool = True,
  beyond_hidden: bool = False,
) -> list[Conditioning]:
  """`geometrize` of one source frame for several targets [(target_pose, motions)], the frame's
  geometry (surfaces, undersurface, colour view) built once: what the token store's per-pair
  renders ask (data_pipeline/rgb_render.py). flow=False leaves the flow out (zeros, invalid)."""
  cfg = config or GeometrizerConfig()
  if not isinstance(cfg, GeometrizerConfig):
    raise ValueError(
      f"config must be a GeometrizerConfig (GeometrizerConfig(**d) from a dict), got {type(cfg).__name__}"
    )
  depth, valid = validation.check_depth(depth)
  K = validation.check_intrinsics(K)
  pose = validation.check_se3("pose", pose)
  seg = validation.check_seg(seg, depth.shape)
  if rgb is not None:
    rgb = validation.check_rgb(rgb, depth.shape)
  elif beyond_hidden:
    raise ValueError("beyond_hidden colours the surfaces behind hidden space: it needs the source rgb")
  checked = [(validation.check_se3("target_pose", t), validation.check_motions(m)) for t, m in targets]
  geometry = view = None
  out = []
  for target_pose, motions in checked:
    local_pose, target_pose, motions = to_local_frame(pose, target_pose, motions)
    if geometry is None:  # the local frame depends on the source pose only: built once
      points = backproject(depth, K, local_pose)
      geometry = FrameGeometry(depth, valid, seg, K, local_pose, cfg, points)
      if rgb is not None:
        view = ColourView.build(rgb, depth, geometry.surfaces, K, local_pose)
    objects = geometry.objects(motions)
    sparse, sparse_valid, kind, label = render_sparse_depth(objects, motions, K, target_pose, depth.shape)
    if flow:
      flow_px, flow_valid = reproject_flow(depth, valid, seg, K, local_pose, target_pose, motions, points)
    else:
      flow_px, flow_valid = np.zeros(depth.shape + (2,), np.float32), np.zeros(depth.shape, bool)
    colour = colour_valid = beyond = None
    if view is not None:

      def back(_, label, motions=motions):  # target-time world -> source-time world: the inverse motion
        m = motion_of(label, motions)
        return None if m is None else np.linalg.inv(m)

      def colour_of(d, v, l, target_pose=target_pose, back=back, views=(view,)):  # the source's colour
        return render_colour(d, v, l, K, target_pose, list(views), back, COLOUR_DEPTH_TOL, cfg.epsilon)

      colour, colour_valid = colour_of(sparse, sparse_valid, label)
      if beyond_hidden:
        beyond = render_beyond_hidden(objects, motions, K, target_pose, kind, colour_of)
    out.append(
      validation.check_conditioning(
        Conditioning(flow_px, flow_valid, sparse, sparse_valid, kind, label, colour, colour_valid, beyond)
      )
    )
  return out


def to_local_frame(pose: np.ndarray, target_pose: np.ndarray, motions):
  """The same scene in a world frame centred on the source camera (flow and z-depth do not
  change): meshes are rendered in float32, which far from the origin (poses translated by
  1e6) would round vertices by centimetres and kill valid depth."""
  shift, unshift = np.eye(4), np.eye(4)
  shift[:3, 3], unshift[:3, 3] = -pose[:3, 3], pose[:3, 3]
  if motions is not None:
    motions = {label: shift @ m @ unshift for label, m in motions.items()}
  return shift @ pose, shift @ target_pose, motions
