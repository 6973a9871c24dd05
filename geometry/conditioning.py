"""Gamma's outputs, and the two steps shared by the single-frame and the memory geometrizer:
rendering the moved composite geometry from the target camera (sparse depth) and reprojecting
moved source points (flow)."""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry.camera import backproject, camera_z, project, transform_points, world_to_camera
from geometry.render import NO_HIT, RenderItem, render_first_hit

BACKGROUND = 0  # the label that keeps the scene's full hidden volume

# What a pixel's first hit is (`Conditioning.hit_kind`). HIT_BEHIND_SURFACE: the back of
# the space just behind an observed surface, i.e. the ray came from hidden space through
# something that was seen as solid (a camera behind a wall).
HIT_NOTHING, HIT_SURFACE, HIT_UNKNOWN_SURFACE, HIT_UNDERSURFACE, HIT_BEHIND_SURFACE = 0, 1, 2, 3, 4
_KIND_SHIFT = 16


@dataclasses.dataclass
class BeyondHidden:
  """Where a target pixel's first hit is hidden space (an object's undersurface: the unseen
  volume behind what the source saw), the first observed surface of known motion behind it,
  with its depth and its colour from the source (geometry/colour.py). Whether that surface
  shows depends on what the hidden space holds, which the geometry cannot know; the
  simulator's composite="observed" shows it, everywhere or where Psi's predicted depth
  agrees (SimulatorConfig.hidden_gate_tol)."""

  depth: np.ndarray  # (H, W) float32 z-depth, 0 where invalid
  rgb: np.ndarray  # (H, W, 3) float32, 0 where invalid
  valid: np.ndarray  # (H, W) bool: hidden first hit, an observed surface behind it, coloured


@dataclasses.dataclass
class Conditioning:
  """Geometric conditioning for the target frame (arrays are on the (H, W) pixel grid).

  `flow` lives on the *source* grid (target = source + flow); `depth` on the target grid.
  `hit_kind` / `hit_label` say what the target ray hit first (diagnostics and pictures).
  `rgb` / `rgb_valid` (only when the source colours were given, else None): the source
  colours carried to the target grid through the same surfaces and z-test as `depth`
  (geometry/colour.py); rgb_valid is a subset of depth_valid.
  """

  flow: np.ndarray  # (H, W, 2) float32, (dx, dy) pixels, 0 where invalid
  flow_valid: np.ndarray  # (H, W) bool
  depth: np.ndarray  # (H, W) float32 sparse target z-depth, 0 where invalid
  depth_valid: np.ndarray  # (H, W) bool
  hit_kind: np.ndarray  # (H, W) int8, HIT_* codes
  hit_label: np.ndarray  # (H, W) int64 label of the first hit (-1 if none)
  rgb: np.ndarray | None = None  # (H, W, 3) float32 target colour from the source, 0 where invalid
  rgb_valid: np.ndarray | None = None  # (H, W) bool
  beyond: BeyondHidden | None = None  # only when asked for (geometrize(..., beyond_hidden=True))

  def patch_valid(self, patch: int, which: str = "depth", max_depth_jump: float = 0.05) -> np.ndarray:
    """(H/patch, W/patch) bool: true where every pixel of the patch is valid.

    which="rgb": every pixel rgb_valid and no depth discontinuity inside the patch: the
    target depth of horizontally or vertically adjacent pixels of the patch differs by at
    most max_depth_jump x the smaller of the two (the patch was rendered reliably)."""
    if which not in ("depth", "flow", "rgb"):
      raise ValueError(f"which must be 'depth', 'flow' or 'rgb', got {which!r}")
    if which == "rgb" and self.rgb_valid is None:
      raise ValueError("patch_valid(which='rgb'): this conditioning has no rgb (geometrize was called without rgb)")
    valid = {"depth": self.depth_valid, "flow": self.flow_valid, "rgb": self.rgb_valid}[which]
    h, w = valid.shape
    if not isinstance(patch, (int, np.integer)) or patch <= 0 or h % patch or w % patch:
      raise ValueError(f"patch must be a positive integer dividing the image size {(h, w)}, got {patch!r}")
    if which == "rgb":
      jump = float(max_depth_jump)
      if not np.isfinite(jump) or jump < 0:
        raise ValueError(f"max_depth_jump must be a finite number >= 0, got {max_depth_jump!r}")
      valid = valid & ~_depth_jumps(self.depth, patch, jump)
    return valid.reshape(h // patch, patch, w // patch, patch).all(axis=(1, 3))


def _depth_jumps(depth: np.ndarray, patch: int, jump: float) -> np.ndarray:
  """(H, W) bool: the pixel and its right or lower neighbour in the same patch differ in
  depth by more than `jump` x the smaller of the two."""
  d = depth.astype(np.float64)
  out = np.zeros(d.shape, bool)
  for axis in (0, 1):
    a = d[:-1] if axis == 0 else d[:, :-1]
    b = d[1:] if axis == 0 else d[:, 1:]
    bad = np.abs(a - b) > jump * np.minimum(a, b)
    inside = (np.arange(a.shape[axis]) % patch) != patch - 1  # the pair does not straddle patches
    bad &= inside[:, None] if axis == 0 else inside[None, :]
    if axis == 0:
      out[:-1] |= bad
    else:
      out[:, :-1] |= bad
  return out


@dataclasses.dataclass
class ObjectGeometry:
  """One object's surface and undersurface in a common (world) frame."""

  label: int
  surface: tuple[np.ndarray, np.ndarray]  # (vertices (V, 3), faces (F, 3))
  undersurface: tuple[np.ndarray, np.ndarray]
  # Undersurface faces whose *back* also invalidates: those lying just behind observed
  # surfaces. The frustum walls are left one-sided, so a camera beside the source camera
  # (outside its frustum) still sees into it (docs/design.md §5).
  opaque_back: tuple[np.ndarray, np.ndarray] | None = None


def motion_of(label: int, motions: dict[int, np.ndarray] | None) -> np.ndarray | None:
  """The object's SE(3), identity for a static scene, None where unknown."""
  if motions is None:
    return np.eye(4)
  return motions.get(label)


def render_sparse_depth(
  objects: list[ObjectGeometry],
  motions,
  K: np.ndarray,
  target_pose: np.ndarray,
  shape: tuple[int, int],
  hidden: bool = True,
):
  """(depth, depth_valid, hit_kind, hit_label): first hits of the moved composite geometry.

  Objects of unknown motion stay where they were seen; hitting them first is invalid.
  hidden=False renders the observed surfaces alone (no undersurface, no opaque back): what
  lies behind the hidden volumes (BeyondHidden).
  """
  items, labels = [], []
  for index, obj in enumerate(objects):
    transform = motion_of(obj.label, motions)
    kind = HIT_SURFACE if transform is not None else HIT_UNKNOWN_SURFACE
    transform = np.eye(4) if transform is None else transform
    labels.append(obj.label)
    identity = np.array_equal(transform, np.eye(4))
    parts = [(obj.surface, kind)] + ([(obj.undersurface, HIT_UNDERSURFACE)] if hidden else [])
    if hidden and obj.opaque_back is not None:
      verts, faces = obj.opaque_back
      # Only the faces the target camera sees from behind can be hit (the rest would
      # be culled): select them here rather than rasterise the whole height field twice.
      moved = verts if identity else transform_points(transform, verts)
      v0 = moved[faces[:, 0]]
      n = np.cross(moved[faces[:, 1]] - v0, moved[faces[:, 2]] - v0)
      behind = np.einsum("ij,ij->i", n, target_pose[:3, 3] - v0) < 0
      parts.append(((verts, faces[behind][:, [0, 2, 1]]), HIT_BEHIND_SURFACE))
    for (verts, faces), k in parts:
      if len(faces):
        moved = verts if identity else transform_points(transform, verts)
        items.append(RenderItem(moved, faces, (k << _KIND_SHIFT) | index))
  depth = np.zeros(shape, np.float32)
  kind = np.full(shape, HIT_NOTHING, np.int8)
  label = np.full(shape, -1, np.int64)
  if not items:
    return depth, np.zeros(shape, bool), kind, label
  # The depth buffer is 24-bit: its error grows like z^2 / znear, so znear is set as far
  # out as the nearest *surface* allows (half its distance), not at some tiny constant.
  z_items = [camera_z(it.vertices, target_pose) for it in items]
  far = max(max(float(np.abs(z).max()) for z in z_items), 1e-3)
  z_surf = [z for it, z in zip(items, z_items) if (it.code >> _KIND_SHIFT) in (HIT_SURFACE, HIT_UNKNOWN_SURFACE)]
  z_surf = np.concatenate(z_surf) if z_surf else np.zeros(0)
  z_surf = z_surf[z_surf > 0]
  near = 0.5 * float(z_surf.min()) if z_surf.size else far * 1e-3
  near = min(max(near, far * 1e-5), far * 0.5)
  code, rendered = render_first_hit(items, K, target_pose, shape, znear=near, zfar=far * 2.0)
  hit = code != NO_HIT
  kind[hit] = code[hit] >> _KIND_SHIFT
  label[hit] = np.asarray(labels)[code[hit] & ((1 << _KIND_SHIFT) - 1)]
  depth_valid = hit & (kind == HIT_SURFACE) & (rendered > 0)
  return np.where(depth_valid, rendered, np.float32(0)), depth_valid, kind, label


def render_beyond_hidden(objects, motions, K, target_pose, hit_kind: np.ndarray, colour) -> BeyondHidden:
  """BeyondHidden of a target view whose first hits are `hit_kind`: the observed surfaces
  alone rendered (render_sparse_depth(hidden=False)) on the pixels whose first hit is an
  undersurface, coloured by `colour(depth, valid, label) -> (rgb, rgb_valid)`."""
  depth, valid, _, label = render_sparse_depth(objects, motions, K, target_pose, hit_kind.shape, hidden=False)
  rgb, rgb_valid = colour(depth, valid & (hit_kind == HIT_UNDERSURFACE), label)
  return BeyondHidden(np.where(rgb_valid, depth, np.float32(0)).astype(np.float32), rgb, rgb_valid)


def reproject_flow(
  depth: np.ndarray,
  valid: np.ndarray,
  seg: np.ndarray,
  K: np.ndarray,
  pose: np.ndarray,
  target_pose: np.ndarray,
  motions,
  points: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
  """Flow on the source grid: back-project, move by the pixel's own object, re-project.
  `points`: the float64 back-projection of `depth`, if the caller already has it."""
  shape = depth.shape
  points = backproject(depth, K, pose) if points is None else points
  known = np.zeros(shape, bool)
  moved = points.copy()
  for label in np.unique(seg[valid]):
    transform = motion_of(int(label), motions)
    if transform is None:
      continue
    m = valid & (seg == label)
    known |= m
    moved[m] = transform_points(transform, points[m])
  uv, z = project(world_to_camera(moved, target_pose), K)
  cols, rows = np.meshgrid(np.arange(shape[1], dtype=np.float64), np.arange(shape[0], dtype=np.float64))
  source_uv = np.stack([cols, rows], -1)
  flow_valid = known & (z > 1e-9) & np.all(np.isfinite(uv), axis=-1)
  flow = np.where(flow_valid[..., None], uv - source_uv, 0.0).astype(np.float32)
  return flow, flow_valid
