"""mu: the persistent scene memory. Per object, fused surface meshes and an occupancy volume
in one world frame, moved by object motions and carved by every new depth map.

    memory = SceneMemory()                       # grid bounds from the first frame
    memory.integrate(depth, K, pose, seg, motions, rgb=None)   # motions: previous frame -> this one
    cond = memory.geometrize(target_pose, motions)   # Gamma({D_0..D_t}, K, P, {T})
    cond.rgb, cond.rgb_valid                         # when frames came with rgb
    memory.surface_points(label)                     # (N, 3) fused surface, world
    memory.query(t)                                  # the scene as it was at frame t

Surfaces are the depth-map triangles of each frame (grazing ones dropped), stored as
fragments; where a new frame sees a stored surface again the `policy` decides: overwrite
(drop the old triangles there, default), refine (average old and new depth there, then
overwrite) or preserve (keep the old, add only what is new). Occupancy: see occupancy.py.
An object whose motion is unknown when a frame arrives is forgotten and rebuilt from that
frame on (its stored geometry is somewhere we do not know).

Colour: a frame integrated with `rgb` keeps its image, the depth its surface triangles were
built from and which triangles it kept (colour.ColourView, about 24 bytes per pixel).
geometrize colours each depth-valid target pixel from the most recent frame that saw its
point (the point lies on a triangle that frame kept, at that frame's depth), moving it back
to that frame by the object's motions since; an object forgotten for unknown motion has no
colour from the frames before (geometry/colour.py).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from geometry import validation
from geometry.camera import backproject, project, transform_points, world_to_camera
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
from geometry.geometrizer import FrameGeometry, GeometrizerConfig, GeometryFields, object_extent
from geometry.occupancy import DepthFrame, VoxelVolume
from geometry.surface import surface_meshes

log = logging.getLogger(__name__)
POLICIES = ("overwrite", "refine", "preserve")


@dataclasses.dataclass(frozen=True)
class MemoryConfig(GeometryFields):
  """mu's parameters: Gamma's shared ones (GeometryFields: epsilon, max_angle_deg,
  extent_scale, min_extent) and the grids' and fusion's own."""

  resolution: int = 128  # voxels along the longest side of every object's grid
  # World-frame box of the background grid ((x0, y0, z0), (x1, y1, z1)); None: the first
  # frame's points and camera, padded by bounds_margin of the box size on every side.
  bounds: tuple | None = None
  bounds_margin: float = 0.1
  truncation_voxels: float = 2.0  # signed-distance band of the occupancy fields
  policy: str = "overwrite"
  reobserved_tol: float = 0.02  # relative depth agreement for "this pixel sees a stored surface"
  # geometrize: also accept what the last frame's exact geometry makes valid (see there).
  exact_last_frame: bool = True

  def __post_init__(self):
    super().__post_init__()
    validation.check_positive("truncation_voxels", self.truncation_voxels)
    validation.check_positive("reobserved_tol", self.reobserved_tol)
    if self.policy not in POLICIES:
      raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
    if not 4 <= int(self.resolution) <= 1024:
      raise ValueError(f"resolution must be in [4, 1024], got {self.resolution}")
    if self.bounds is not None:
      lo, hi = (np.asarray(b, np.float64) for b in self.bounds)
      if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"bounds must be ((x0, y0, z0), (x1, y1, z1)) with x1 > x0 etc., got {self.bounds}")

  def geometrizer(self) -> GeometrizerConfig:
    return GeometrizerConfig(**self.geometry_fields())


@dataclasses.dataclass
class _Fragment:
  vertices: np.ndarray  # (V, 3) world, current frame
  faces: np.ndarray  # (F, 3)
  frame: int


@dataclasses.dataclass
class _Object:
  label: int
  volume: VoxelVolume
  extent: float
  fragments: list = dataclasses.field(default_factory=list)

  def surface(self) -> tuple[np.ndarray, np.ndarray]:
    frags = [f for f in self.fragments if len(f.faces)]
    if not frags:
      return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    offsets = np.cumsum([0] + [len(f.vertices) for f in frags[:-1]])
    return (
      np.concatenate([f.vertices for f in frags]),
      np.concatenate([f.faces + o for f, o in zip(frags, offsets)]).astype(np.int32),
    )

  def transport(self, transform: np.ndarray) -> None:
    self.volume.transport(transform)
    for f in self.fragments:
      f.vertices = transform_points(transform, f.vertices)


@dataclasses.dataclass
class MemorySnapshot:
  """The memory's scene at one frame (query(t)): per-object geometry and that frame's camera."""

  frame: int
  pose: np.ndarray
  K: np.ndarray
  objects: dict[int, ObjectGeometry]

  def surface_points(self, label: int | None = None) -> np.ndarray:
    return _points_of([o for l, o in self.objects.items() if label is None or l == label])


def _points_of(objects) -> np.ndarray:
  pts = []
  for o in objects:
    verts, faces = o.surface
    if len(faces):
      pts.append(verts[np.unique(faces)])
  return np.concatenate(pts) if pts else np.zeros((0, 3))


class SceneMemory:
  """Persistent scene memory mu (see the module docstring). `SceneMemory(resolution=64)`
  overrides single MemoryConfig fields."""

  def __init__(self, config: MemoryConfig | None = None, **overrides):
    cfg = config or MemoryConfig()
    if not isinstance(cfg, MemoryConfig):
      raise ValueError(f"config must be a MemoryConfig (MemoryConfig(**d) from a dict), got {type(cfg).__name__}")
    self.config = dataclasses.replace(cfg, **overrides) if overrides else cfg
    self._objects: dict[int, _Object] = {}
    self._poses: list[np.ndarray] = []
    self._Ks: list[np.ndarray] = []
    self._to_current: list[dict[int, np.ndarray | None]] = []  # per frame: label -> frame t -> now
    self._last = None
    self._last_geometry: FrameGeometry | None = None  # the last frame's exact geometry
    self._scene: list[ObjectGeometry] = []  # every object's meshes, world, now (see integrate)
    self._views: list[ColourView | None] = []  # per frame: its colour (None: integrated without rgb)

  # ------------------------------------------------------------------ state
  @property
  def frames(self) -> int:
    return len(self._poses)

  @property
  def labels(self) -> list[int]:
    return sorted(self._objects)

  def _check_label(self, label):
    if label is not None and label not in self._objects:
      raise ValueError(f"label {label} is not in the memory (labels: {self.labels})")

  # -------------------------------------------------------------- integrate
  def integrate(self, depth, K, pose, seg=None, motions=None, rgb=None) -> None:
    """Transport stored geometry by `motions` (previous frame -> this one; None = static),
    carve every volume with this depth and fuse this frame's surfaces. `rgb`: None or the
    frame's image (H, W, 3) float in [0, 1], kept as the colour of its surfaces."""
    cfg = self.config
    depth, valid = validation.check_depth(depth)
    K = validation.check_intrinsics(K)
    pose = validation.check_se3("pose", pose)
    seg = validation.check_seg(seg, depth.shape)
    motions = validation.check_motions(motions)
    if rgb is not None:
      rgb = validation.check_rgb(rgb, depth.shape)
    if self._last is not None and depth.shape != self._last["depth"].shape:
      raise ValueError(f"depth shape {depth.shape} differs from the memory's frames {self._last['depth'].shape}")
    frame = self.frames
    self._transport(motions)
    points = backproject(depth, K, pose)
    labels = [int(l) for l in np.unique(seg[valid])]
    if frame == 0 and not np.any(valid):
      log.warning("first frame has no valid depth: the memory stays empty until a frame has some")
    self._create_volumes(labels, points, valid, seg, pose)
    near = float(depth[valid].min()) if np.any(valid) else 0.0
    prepared = DepthFrame(depth, valid, seg)
    for label, obj in self._objects.items():
      mask = None
      if label != BACKGROUND and label in labels:
        extent = object_extent(points[valid & (seg == label)], cfg.geometrizer())
        if obj.volume.active_fraction == 1.0:  # created by this frame: claim its slab
          mask = valid & (seg == label)
        obj.extent = max(obj.extent, extent)
      obj.volume.carve(prepared, K, pose, cfg.epsilon, cfg.truncation_voxels * obj.volume.voxel, near, mask, obj.extent)
    fused_depth, new = self._fuse_surfaces(depth, valid, seg, K, pose, frame)
    view = None
    if rgb is not None and new:
      view = ColourView.build(np.array(rgb, np.float32), fused_depth, new, K, pose)
    self._views.append(view)
    self._poses.append(pose)
    self._Ks.append(K)
    self._to_current.append({label: np.eye(4) for label in self._objects})
    self._last = dict(depth=depth, valid=valid, seg=seg, K=K, pose=pose, points=points)
    # What geometrize renders, brought up to date here once per frame: the grids remesh only
    # the blocks this frame carved (occupancy.py), and the last frame's exact geometry is
    # built once for every target and motions geometrize is asked for.
    self._last_geometry = None
    if cfg.exact_last_frame and np.any(valid):
      self._last_geometry = FrameGeometry(depth, valid, seg, K, pose, cfg.geometrizer(), points)
    self._scene = [
      ObjectGeometry(label, obj.surface(), obj.volume.undersurface()) for label, obj in sorted(self._objects.items())
    ]

  def _transport(self, motions) -> None:
    for label in list(self._objects):
      transform = motion_of(label, motions)
      if transform is None:
        log.info("label %d: unknown motion, forgetting its stored geometry", label)
        del self._objects[label]
        for entry in self._to_current:
          entry[label] = None
        # A frame's colour is kept while some object it saw can still be placed.
        for f, view in enumerate(self._views):
          if view is not None and all(self._to_current[f].get(l) is None for l in view.labels):
            self._views[f] = None
        continue
      if not np.allclose(transform, np.eye(4), atol=1e-12):
        self._objects[label].transport(transform)
      for entry in self._to_current:
        if entry.get(label) is not None:
          entry[label] = transform @ entry[label]

  def _create_volumes(self, labels, points, valid, seg, pose) -> None:
    cfg = self.config
    res = int(cfg.resolution)
    if BACKGROUND not in self._objects and (np.any(valid) or cfg.bounds is not None):
      if cfg.bounds is not None:
        lo, hi = (np.asarray(b, np.float64) for b in cfg.bounds)
      else:
        pts = np.concatenate([points[valid], pose[None, :3, 3]])
        lo, hi = pts.min(0), pts.max(0)
        pad = cfg.bounds_margin * (hi - lo).max()
        lo, hi = lo - pad, hi + pad
      self._objects[BACKGROUND] = _Object(BACKGROUND, VoxelVolume(lo, hi, res, claim_all=True), cfg.min_extent)
    for label in labels:
      if label in self._objects:
        continue
      # The object only ever claims the slab behind its pixels in the frame that first
      # sees it (later views carve it), so its grid spans that slab and nothing more.
      pts = points[valid & (seg == label)]
      extent = object_extent(pts, cfg.geometrizer())
      rays = pts - pose[:3, 3]
      z = rays @ pose[:3, 2]
      back = pose[:3, 3] + rays * ((z + cfg.epsilon + extent) / z)[:, None]
      corners = np.concatenate([pts, back])
      lo, hi = corners.min(0), corners.max(0)
      pad = cfg.epsilon + (cfg.truncation_voxels + 2) * float((hi - lo).max()) / res
      volume = VoxelVolume(lo - pad, hi + pad, res, claim_all=False)
      self._objects[label] = _Object(label, volume, extent)

  def _fuse_surfaces(self, depth, valid, seg, K, pose, frame):
    """Fuse this frame's surfaces; returns (the depth they were built from, {label: SurfaceMesh})."""
    cfg = self.config
    if cfg.policy in ("refine", "preserve") and frame > 0:
      stored = self._splat_stored(K, pose, depth.shape, seg)
      seen = valid & (np.abs(stored - depth) <= cfg.reobserved_tol * depth + cfg.epsilon)
      if cfg.policy == "refine":
        depth = np.where(seen, 0.5 * (depth + stored), depth).astype(np.float32)
    points = backproject(depth, K, pose)
    new = surface_meshes(points, valid, seg, pose[:3, 3], cfg.max_angle_deg)
    for label, mesh in new.items():
      obj = self._objects.get(label)
      if obj is None:
        continue
      faces = mesh.faces
      if cfg.policy == "preserve" and frame > 0:
        faces = faces[~seen.ravel()[mesh.pixels[faces]].all(1)]
      else:  # overwrite / refine: drop stored triangles this frame sees again
        covered = np.zeros(depth.size, bool)
        covered[mesh.pixels] = True
        covered = covered.reshape(depth.shape) & (seg == label) & valid
        for frag in obj.fragments:
          frag.faces = frag.faces[~self._reobserved(frag, covered, depth, K, pose)]
      obj.fragments = [f for f in obj.fragments if len(f.faces)]
      if len(faces):
        obj.fragments.append(_Fragment(mesh.vertices, faces, frame))
    return depth, new

  def _reobserved(self, frag, covered, depth, K, pose) -> np.ndarray:
    """(F,) stored faces whose centroid lies on this frame's surface of the same label:
    it projects between four covered pixels and its depth matches their bilinear depth."""
    if len(frag.faces) == 0:
      return np.zeros(0, bool)
    h, w = depth.shape
    centroid = frag.vertices[frag.faces].mean(1)
    uv, z = project(world_to_camera(centroid, pose), K)
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    u, v = np.where(ok, uv[:, 0], 0), np.where(ok, uv[:, 1], 0)
    c0, r0 = np.minimum(np.floor(u).astype(np.int64), w - 2), np.minimum(np.floor(v).astype(np.int64), h - 2)
    fu, fv = u - c0, v - r0
    d = np.zeros(len(z))
    all_covered = ok.copy()
    for dr, dc, wt in ((0, 0, (1 - fu) * (1 - fv)), (0, 1, fu * (1 - fv)), (1, 0, (1 - fu) * fv), (1, 1, fu * fv)):
      all_covered &= covered[r0 + dr, c0 + dc] | (wt == 0)
      d += wt * depth[r0 + dr, c0 + dc]
    # At the surface's border not all four are covered: fall back to the nearest pixel.
    rn, cn = np.rint(v).astype(np.int64), np.rint(u).astype(np.int64)
    d = np.where(all_covered, d, depth[rn, cn])
    ok &= all_covered | covered[rn, cn]
    return ok & (np.abs(z - d) <= self.config.reobserved_tol * d + self.config.epsilon)

  def _splat_stored(self, K, pose, shape, seg) -> np.ndarray:
    """(H, W) nearest stored surface depth of the pixel's own label (inf where none),
    from the stored vertices splatted to their nearest pixel."""
    h, w = shape
    out = np.full(h * w, np.inf)
    for label, obj in self._objects.items():
      verts, faces = obj.surface()
      if len(faces) == 0:
        continue
      uv, z = project(world_to_camera(verts[np.unique(faces)], pose), K)
      col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
      ok = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
      flat = (row[ok] * w + col[ok]).astype(np.int64)
      mine = seg.ravel()[flat] == label
      np.minimum.at(out, flat[mine], z[ok][mine])
    return out.reshape(h, w)

  # ----------------------------------------------------------------- output
  def _geometry(self) -> list[ObjectGeometry]:
    return self._scene

  def geometrize(self, target_pose, motions=None, K=None, shape=None, beyond_hidden: bool = False) -> Conditioning:
    """Gamma from the accumulated memory: sparse depth from every frame seen so far, flow
    from the last frame's depth. `motions`: last integrated frame -> target. beyond_hidden
    (frames integrated with rgb): also cond.beyond (geometry.conditioning.BeyondHidden), from
    the memory's surfaces coloured by its frames."""
    if self._last is None:
      raise ValueError("the memory is empty: integrate a frame first")
    target_pose = validation.check_se3("target_pose", target_pose)
    motions = validation.check_motions(motions)
    K = self._last["K"] if K is None else validation.check_intrinsics(K)
    shape = self._last["depth"].shape if shape is None else validation.check_image_shape(shape)
    sparse, sparse_valid, kind, label = render_sparse_depth(self._geometry(), motions, K, target_pose, shape)
    last = self._last
    if self._last_geometry is not None:
      # The last frame's exact (frustum-aligned) hidden space contains the memory's true
      # hidden space, so its valid pixels are valid for the memory too; the grids then
      # add what earlier frames saw, without their voxel error at the last frame's edges.
      exact = self._last_geometry.objects(motions)
      d1, v1, k1, l1 = render_sparse_depth(exact, motions, K, target_pose, shape)
      sparse, sparse_valid = np.where(v1, d1, sparse), v1 | sparse_valid
      kind, label = np.where(v1, k1, kind), np.where(v1, l1, label)
    if shape == last["depth"].shape:
      flow, flow_valid = reproject_flow(
        last["depth"], last["valid"], last["seg"], last["K"], last["pose"], target_pose, motions, last["points"]
      )
    else:  # flow lives on the source grid; another size has none
      flow, flow_valid = np.zeros(shape + (2,), np.float32), np.zeros(shape, bool)
    colour = colour_valid = beyond = None
    coloured = any(v is not None for v in self._views)
    if coloured:
      colour, colour_valid = self._colour(sparse, sparse_valid, label, K, target_pose, motions)
    if beyond_hidden:
      if not coloured:
        raise ValueError("beyond_hidden colours the surfaces behind hidden space: integrate frames with rgb")
      beyond = render_beyond_hidden(
        self._geometry(), motions, K, target_pose, kind, lambda d, v, l: self._colour(d, v, l, K, target_pose, motions)
      )
    return validation.check_conditioning(
      Conditioning(flow, flow_valid, sparse, sparse_valid, kind, label, colour, colour_valid, beyond)
    )

  def _colour(self, depth, depth_valid, hit_label, K, target_pose, motions):
    """Target colours from the frames integrated with rgb, the most recent first."""
    frames = [f for f in range(self.frames - 1, -1, -1) if self._views[f] is not None]

    def back(i, label):  # target -> now (last frame) -> frame f, in world coordinates
      to_target, to_now = motion_of(label, motions), self._to_current[frames[i]].get(label)
      if to_target is None or to_now is None:
        return None
      return np.linalg.inv(to_target @ to_now)

    cfg = self.config
    return render_colour(
      depth,
      depth_valid,
      hit_label,
      K,
      target_pose,
      [self._views[f] for f in frames],
      back,
      cfg.reobserved_tol,
      cfg.epsilon,
    )

  def surface_points(self, label: int | None = None) -> np.ndarray:
    """(N, 3) fused surface points (world, current frame) of one object or all."""
    self._check_label(label)
    return _points_of(
      [ObjectGeometry(l, o.surface(), (None, None)) for l, o in self._objects.items() if label is None or l == label]
    )

  def surface_mesh(self, label: int):
    """trimesh.Trimesh of an object's fused surface (world, current frame)."""
    import trimesh

    self._check_label(label)
    verts, faces = self._objects[label].surface()
    return trimesh.Trimesh(verts, faces, process=False)

  def undersurface_mesh(self, label: int):
    """trimesh.Trimesh of the boundary of an object's hidden space (faces look into free space)."""
    import trimesh

    self._check_label(label)
    verts, faces = self._objects[label].volume.undersurface()
    return trimesh.Trimesh(verts, faces, process=False)

  def hidden_volume(self, label: int) -> VoxelVolume:
    self._check_label(label)
    return self._objects[label].volume

  def query(self, t: int) -> MemorySnapshot:
    """mu_t(t'): the scene geometry at an earlier frame t, from everything fused so far."""
    if not isinstance(t, (int, np.integer)) or not 0 <= t < self.frames:
      raise ValueError(f"t must be a frame index in [0, {self.frames}), got {t!r}")
    objects = {}
    for geom in self._geometry():
      to_now = self._to_current[t].get(geom.label)
      if to_now is None:
        continue  # unknown motion since t: where it was then is not known
      back = np.linalg.inv(to_now)
      objects[geom.label] = ObjectGeometry(
        geom.label,
        (transform_points(back, geom.surface[0]), geom.surface[1]),
        (transform_points(back, geom.undersurface[0]), geom.undersurface[1]),
      )
    return MemorySnapshot(int(t), self._poses[t], self._Ks[t], objects)

  # ---------------------------------------------------------------- export
  def export(self, directory, fmt: str = "ply"):
    """Per-object surface / undersurface meshes (PLY files or one GLB) and scene_points.ply."""
    from geometry.export import export_memory

    return export_memory(self, directory, fmt)

  def render_picture(self, pose=None, K=None, shape=None) -> np.ndarray:
    """(H, W, 3) float32 picture of the memory (default: from the last camera)."""
    from geometry.export import render_memory_picture

    if self._last is None:
      raise ValueError("the memory is empty: integrate a frame first")
    pose = self._last["pose"] if pose is None else validation.check_se3("pose", pose)
    K = self._last["K"] if K is None else validation.check_intrinsics(K)
    shape = self._last["depth"].shape if shape is None else tuple(shape)
    return render_memory_picture(self._geometry(), K, pose, shape)
