"""A per-object occupancy volume in a rigidly moving world-aligned voxel grid (mu's U^(o)).

Two fields, both truncated signed distances along camera rays in units of `truncation`,
both only ever raised (max), so carving is monotone:
  free:   > 0 where some view saw through the voxel (in front of depth + epsilon);
  claim:  > 0 where the voxel may hold this object: the background claims everything; an
          object claims the slab [D + eps, D + eps + extent] behind its own pixels
          (docs/design.md §5: a moved object must not drag the scene's hidden volume).
Hidden = claimed and not free; the undersurface is the zero level set of max(free, -claim),
extracted by marching cubes with sub-voxel accuracy along rays, block by block: a carve that
changes a few blocks remeshes only those (block_isosurface.py).

Transporting the volume by an object's motion only changes `world_from_grid` (no
resampling, so no blur and nothing carved comes back). Carving projects voxel centres into
the image (no ray marching); the frustum is dilated by one voxel footprint so that the
staircase of a coarse grid does not block rays along the frustum walls, and space nearer
than the closest observed surface is observed (docs/design.md §5).
"""

from __future__ import annotations

import numpy as np

from geometry.block_isosurface import BlockIsosurface
from geometry.camera import transform_points


class VoxelVolume:
  def __init__(
    self,
    lower: np.ndarray,
    upper: np.ndarray,
    resolution: int,
    claim_all: bool,
    world_from_grid: np.ndarray | None = None,
  ):
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    self.voxel = float(np.max(upper - lower)) / resolution
    self.shape = tuple(int(max(2, np.ceil(e / self.voxel))) for e in (upper - lower))
    self.origin = lower + 0.5 * self.voxel  # centre of voxel (0, 0, 0), grid frame
    self.world_from_grid = np.eye(4) if world_from_grid is None else np.asarray(world_from_grid, np.float64)
    self.claim_all = claim_all
    self.free = np.full(self.shape, -1.0, np.float32)
    self.claim = np.full(self.shape, 1.0 if claim_all else -1.0, np.float32)
    self._mesh = None  # grid-frame undersurface, None after a carve
    self._isosurface = BlockIsosurface()
    self._active = None  # flat indices of voxels a view can still change; None = all
    self._active_centres = None

  def transport(self, transform: np.ndarray) -> None:
    self.world_from_grid = transform @ self.world_from_grid

  def _active_voxels(self):
    """(grid-frame centres (3, N) float32, flat indices (N,)) of the voxels a view can change.

    Carving only raises `free`; a voxel at +1 never changes again, and for an object a
    voxel it never claimed cannot become its hidden space, so every later view touches
    only the still-undecided voxels (behind surfaces and outside the frusta)."""
    if self._active is None:
      idx = np.arange(self.free.size, dtype=np.int64)
      i, rest = np.divmod(idx, self.shape[1] * self.shape[2])
      j, k = np.divmod(rest, self.shape[2])
      centres = np.stack([i, j, k]).astype(np.float32) * np.float32(self.voxel)
      centres += self.origin.astype(np.float32)[:, None]
      self._active, self._active_centres = idx, centres
    return self._active_centres, self._active

  def carve(
    self,
    frame: DepthFrame,
    K: np.ndarray,
    pose: np.ndarray,
    epsilon: float,
    truncation: float,
    near: float = 0.0,
    claim_mask: np.ndarray | None = None,
    extent: float = 0.0,
  ) -> None:
    """Raise `free` by one view. For an object, `claim_mask` (its pixels, given in the view
    that creates the volume) claims the slab behind them as its possible hidden space."""
    h, w = frame.shape
    centres, idx = self._active_voxels()
    if idx.size == 0:
      return
    cam_from_grid = np.linalg.inv(pose) @ self.world_from_grid
    r, t = cam_from_grid[:3, :3].astype(np.float32), cam_from_grid[:3, 3].astype(np.float32)
    cx, cy, cz = centres
    z = cx * r[2, 0] + cy * r[2, 1] + cz * r[2, 2] + t[2]
    in_front = z > np.float32(1e-6)
    inv_z = np.float32(1.0) / np.where(in_front, z, np.float32(1))
    u = (cx * r[0, 0] + cy * r[0, 1] + cz * r[0, 2] + t[0]) * inv_z * np.float32(K[0, 0]) + np.float32(K[0, 2])
    v = (cx * r[1, 0] + cy * r[1, 1] + cz * r[1, 2] + t[1]) * inv_z * np.float32(K[1, 1]) + np.float32(K[1, 2])
    margin = np.float32(self.voxel * K[0, 0]) * inv_z + np.float32(0.5)
    inside = in_front & (u > -margin) & (u < (w - 1) + margin) & (v > -margin) & (v < (h - 1) + margin)
    sel = np.flatnonzero(inside)  # voxels outside this frustum learn nothing from it
    flat_free = self.free.reshape(-1)
    if sel.size:
      zs = z[sel]
      d, ok, nearest = frame.sample(u[sel], v[sel])
      inv_t = np.float32(1.0 / truncation)
      free = (d + np.float32(epsilon) - zs) * inv_t
      np.clip(free, -1, 1, out=free)
      free[~ok] = -1
      if near > 0:
        free[zs < np.float32(near)] = 1
      gi = idx[sel]
      flat_free[gi] = np.maximum(flat_free[gi], free)
      if claim_mask is not None and not self.claim_all:
        mine = ok & claim_mask.ravel()[nearest]
        start = d[mine] + np.float32(epsilon)
        slab = np.minimum(zs[mine] - start, start + np.float32(extent) - zs[mine]) * inv_t
        flat_claim = self.claim.reshape(-1)
        gm = gi[mine]
        flat_claim[gm] = np.maximum(flat_claim[gm], np.clip(slab, -1, 1))
    keep = flat_free[idx] < 1
    if not self.claim_all:
      keep &= self.claim.reshape(-1)[idx] > -1
    self._active, self._active_centres = idx[keep], centres[:, keep]
    self._mesh = None

  @property
  def active_fraction(self) -> float:
    """Fraction of voxels the next view still has to project (1.0 before the first)."""
    return 1.0 if self._active is None else len(self._active) / self.free.size

  @property
  def blocks_meshed(self) -> int:
    """Marching-cubes blocks run so far (block_isosurface.py): what the carves cost to remesh."""
    return self._isosurface.blocks_meshed

  def free_field(self) -> np.ndarray:
    """max(free, -claim): positive where the voxel is not this object's hidden space."""
    return np.maximum(self.free, -self.claim)

  def hidden_fraction(self) -> float:
    return float(np.mean(self.free_field() < 0))

  def undersurface(self) -> tuple[np.ndarray, np.ndarray]:
    """(vertices world, faces) of the hidden space's boundary, facing free space (cached)."""
    if self._mesh is None:
      field = self.free_field()
      # Outside the grid: hidden for the background (unknown), free for an object.
      field = np.pad(field, 1, constant_values=-1.0 if self.claim_all else 1.0)
      verts, faces = self._isosurface.update(field)
      self._mesh = (self.origin - self.voxel) + verts * self.voxel, faces  # grid frame
    verts, faces = self._mesh
    return transform_points(self.world_from_grid, verts), faces


class DepthFrame:
  """One depth map prepared for sampling at many sub-pixel points (shared by all volumes).

  Bilinear where the four neighbouring pixels are valid and share a label (a grazing floor
  sampled at the nearest pixel is off by far more than epsilon), else the smallest valid
  neighbour across depth edges (conservative: carves less)."""

  def __init__(self, depth: np.ndarray, valid: np.ndarray, seg: np.ndarray):
    self.shape = depth.shape
    d = np.where(valid, depth, np.float32(np.inf)).astype(np.float32)
    a, b, c, e = d[:-1, :-1], d[:-1, 1:], d[1:, :-1], d[1:, 1:]
    s0 = seg[:-1, :-1]
    self.smooth = (
      np.isfinite(a)
      & np.isfinite(b)
      & np.isfinite(c)
      & np.isfinite(e)
      & (seg[:-1, 1:] == s0)
      & (seg[1:, :-1] == s0)
      & (seg[1:, 1:] == s0)
    ).ravel()
    self.smallest = np.minimum(np.minimum(a, b), np.minimum(c, e)).ravel()
    self.depth = np.where(valid, depth, np.float32(0)).astype(np.float32)

  def sample(self, u: np.ndarray, v: np.ndarray):
    """(depth (N,) float32, valid (N,), nearest flat pixel (N,)) at pixel coordinates (u, v)."""
    h, w = self.shape
    c0 = np.clip(np.floor(u), 0, w - 2).astype(np.int32)
    r0 = np.clip(np.floor(v), 0, h - 2).astype(np.int32)
    fu = np.clip(u - c0, 0, 1)
    fv = np.clip(v - r0, 0, 1)
    cell = r0 * np.int32(w - 1) + c0
    smooth = self.smooth[cell]
    d = self.smallest[cell]
    i00 = (r0 * np.int32(w) + c0)[smooth]
    fu, fv, flat = fu[smooth], fv[smooth], self.depth.ravel()
    d[smooth] = (flat[i00] * (1 - fu) + flat[i00 + 1] * fu) * (1 - fv) + (
      flat[i00 + w] * (1 - fu) + flat[i00 + w + 1] * fu
    ) * fv
    ok = np.isfinite(d)
    d[~ok] = 0
    nearest = np.clip(np.rint(v), 0, h - 1).astype(np.int32) * np.int32(w) + np.clip(np.rint(u), 0, w - 1).astype(
      np.int32
    )
    return d, ok, nearest
