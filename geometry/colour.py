"""Sparse target RGB: the source views' colours carried to the target view through the same
surfaces and z-test as the sparse depth (Gamma and mu).

A target pixel whose first hit is the surface of an object of known motion (depth_valid) is
back-projected with its rendered depth, moved back into a source frame by the inverse of its
object's motion, and projected into that frame's camera. The surface meshes are the source
depth map's pixel-grid triangles (geometry/surface.py), so the point lands inside the image
of the very triangle it lies on: cell (floor(v), floor(u)), T1 = (a, c, b) where
fu + fv <= 1, else T2 = (b, c, d). The point is accepted only when that triangle was kept (the
same label, not a grazing or depth-edge bridge) and its depth there agrees with the point's.
Its colour is the bilinear interpolation of the cell's four source pixels where both of the
cell's triangles were kept (one continuous surface), else the barycentric interpolation of
the triangle's three. So colours never blend across a depth edge or a label border, and a point is
coloured by a frame only if that frame saw it (the memory asks its frames from the most
recent back).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry.camera import pixel_rays, rotate
from geometry.surface import SurfaceMesh

_RGB_ROW = np.dtype((np.void, 12))  # one float32 RGB pixel as a single item
_BORDER = 1e-2  # pixels (barycentric units of a cell): how far rounding may put a point off its triangle


@dataclasses.dataclass
class ColourView:
  """One source frame's colour as it was seen: its image, the depth its surface triangles were
  built from and, per 2x2 pixel cell, the label of each kept triangle."""

  rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
  depth: np.ndarray  # (H, W) float32 z-depth (0 invalid)
  # (2, H-1, W-1) label of the kept T1 / T2 of each cell; the dtype's minimum where dropped
  triangle_label: np.ndarray
  K: np.ndarray  # (3, 3)
  pose: np.ndarray  # (4, 4) world-from-camera

  labels: frozenset = frozenset()  # the labels of its kept triangles

  @classmethod
  def build(cls, rgb, depth, meshes: dict[int, SurfaceMesh], K, pose) -> ColourView:
    """The view of a frame from its image, depth and the surface meshes built from that depth."""
    labels = frozenset(int(l) for l, mesh in meshes.items() if len(mesh.faces))
    return cls(rgb, depth, triangle_labels(meshes, depth.shape), K, pose, labels)

  @property
  def inverse_depth(self) -> np.ndarray:
    """(H, W) float64 1 / depth (0 where invalid), for depth along a triangle (not kept:
    cheap next to a render, and the memory holds many views)."""
    d = self.depth.astype(np.float64)
    with np.errstate(divide="ignore"):
      return np.where(d > 0, 1.0 / d, 0.0)

  @property
  def nbytes(self) -> int:
    return self.rgb.nbytes + self.depth.nbytes + self.triangle_label.nbytes


def triangle_labels(meshes: dict[int, SurfaceMesh], shape: tuple[int, int]) -> np.ndarray:
  """(2, H-1, W-1) label of the kept triangle T1 (a, c, b) / T2 (b, c, d) of every cell of
  the pixel grid (a, b its top pixels; surface.grid_triangles); the dtype's minimum where none."""
  h, w = shape
  labels = [int(l) for l in meshes]
  small = all(np.iinfo(np.int32).min < l <= np.iinfo(np.int32).max for l in labels)
  dtype = np.int32 if small else np.int64
  out = np.full((2, h - 1, w - 1), np.iinfo(dtype).min, dtype)
  flat = out.reshape(2, -1)
  for label, mesh in meshes.items():
    if not len(mesh.faces):
      continue
    if w > 2:  # T1 = {a, a+1, a+w}: sum - 3 min = w + 1; T2 = {a+1, a+w, a+w+1}: 2w - 1
      # (column by column: NumPy's reductions over a length-3 axis are slow)
      p0, p1, p2 = (mesh.pixels[mesh.faces[:, k]] for k in range(3))
      low = np.minimum(np.minimum(p0, p1), p2)
      second = (p0 + p1 + p2 - 3 * low) != w + 1
    else:  # T1 has two pixels (a, b) in the cell's top row, T2 only one (b)
      px = np.sort(mesh.pixels[mesh.faces], axis=1)
      low = px[:, 0]
      second = (px[:, 1] // w) != (low // w)
    a = low - second  # the cell's top-left pixel
    flat[second.astype(np.intp), a - a // w] = label  # cell index r * (w - 1) + c
  return out


def sample_view(
  view: ColourView, cam_points: np.ndarray, labels: np.ndarray, rel_tol: float, abs_tol: float
) -> tuple[np.ndarray, np.ndarray]:
  """((M,) indices of the (N, 3) points in the view's camera frame, of `labels` (N,), that
  the view saw, increasing; (M, 3) float32 their colours): see the module docstring."""
  n = len(cam_points)
  none = np.zeros(0, np.intp), np.zeros((0, 3), np.float32)
  if n == 0:
    return none
  h, w = view.depth.shape
  K = view.K
  z = cam_points[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    u = K[0, 0] * cam_points[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam_points[:, 1] / z + K[1, 2]
    margin = 1e-3  # pixels: float error at the image's outer pixel centres
    ok = (z > 0) & (u >= -margin) & (u <= w - 1 + margin) & (v >= -margin) & (v <= h - 1 + margin)
  idx = np.flatnonzero(ok)
  if not len(idx):
    return none
  u, v, z, lab = u[idx], v[idx], z[idx], labels[idx]
  c0 = np.clip(u.astype(np.intp), 0, w - 2)  # u >= -margin: truncation is floor (or 0)
  r0 = np.clip(v.astype(np.intp), 0, h - 2)
  tri_label = view.triangle_label.reshape(2, -1)
  inv_depth, rgb = view.inverse_depth.reshape(-1), view.rgb.reshape(-1, 3)
  done = np.zeros(len(idx), bool)
  parts = []  # (indices into idx, colours)

  # The point's own cell and triangle (nearly every point): weights over the cell's four
  # pixels a, b (top), c, d (bottom); T1 = (a, b, c) has w_d = 0, T2 = (b, c, d) w_a = 0.
  fu, fv = np.clip(u - c0, 0, 1), np.clip(v - r0, 0, 1)
  cell = r0 * (w - 1) + c0
  second = fu + fv > 1
  t1, t2 = tri_label[0, cell] == lab, tri_label[1, cell] == lab
  m = np.where(second, t2, t1)
  if m.any():
    sel = np.flatnonzero(m)
    fu_, fv_, sec, both = fu[sel], fv[sel], second[sel], (t1 & t2)[sel]
    a = (r0 * w + c0)[sel]
    s = fu_ + fv_
    wa, wd = np.maximum(1 - s, 0), np.maximum(s - 1, 0)
    wb, wc = np.where(sec, 1 - fv_, fu_), np.where(sec, 1 - fu_, fv_)
    # z is affine in 1/z across a projected planar triangle, not in z itself.
    inv_tri = wa * inv_depth[a] + wb * inv_depth[a + 1] + wc * inv_depth[a + w] + wd * inv_depth[a + w + 1]
    z_tri = 1.0 / np.maximum(inv_tri, 1e-30)
    agree = np.abs(z_tri - z[sel]) <= rel_tol * z_tri + abs_tol
    # Both triangles of the cell kept: its four pixels are one continuous surface, and
    # bilinear weights over them resample the image a little better (+0.2-0.3 dB PSNR
    # against truth on the synthetic world's moved cameras) than the one triangle's.
    wa = np.where(both, (1 - fu_) * (1 - fv_), wa)
    wb = np.where(both, fu_ * (1 - fv_), wb)
    wc = np.where(both, (1 - fu_) * fv_, wc)
    wd = np.where(both, fu_ * fv_, wd)
    sel, a = sel[agree], a[agree]
    colour = np.zeros((len(sel), 3), np.float32)
    for weight, offset in ((wa, 0), (wb, 1), (wc, w), (wd, w + 1)):  # np.take: much faster than rgb[a]
      colour += weight[agree].astype(np.float32)[:, None] * np.take(rgb, a + offset, axis=0)
    parts.append((sel, colour))
    done[sel] = True

  # The rest: points within _BORDER px of another triangle (rounding at a triangle's border
  # put them in one the surface does not have): the other triangle of the cell and the
  # triangles of the neighbouring cells, their weights clipped to the triangle.
  fu, fv = u - c0, v - r0
  near = (np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv)) < _BORDER) | (np.abs(fu + fv - 1) < _BORDER)
  candidates = [(0, 0, "other")] + [(dr, dc, t) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc for t in (0, 1)]
  for dr, dc, t in candidates:
    rem = np.flatnonzero(~done & near)
    if not len(rem):
      break
    r, c = r0[rem] + dr, c0[rem] + dc
    inside = (r >= 0) & (r <= h - 2) & (c >= 0) & (c <= w - 2)
    r, c = np.clip(r, 0, h - 2), np.clip(c, 0, w - 2)
    fu, fv = u[rem] - c, v[rem] - r
    tri = (~second[rem]).astype(np.intp) if t == "other" else np.full(len(rem), t)
    weights = np.where(
      tri[:, None] == 0,
      np.stack([1 - fu - fv, fu, fv], 1),  # T1 = (a, b, c)
      np.stack([1 - fv, 1 - fu, fu + fv - 1], 1),  # T2 = (b, c, d)
    )
    pix = (r * w + c)[:, None] + np.where(tri[:, None] == 0, np.array([0, 1, w]), np.array([1, w, w + 1]))
    m = inside & (tri_label[tri, r * (w - 1) + c] == lab[rem]) & (weights.min(1) >= -_BORDER)
    if not m.any():
      continue
    wts = np.clip(weights[m], 0, None)
    wts /= np.maximum(wts.sum(1, keepdims=True), 1e-12)
    pix = pix[m]
    z_tri = 1.0 / np.maximum(np.sum(wts * inv_depth[pix], axis=1), 1e-30)
    agree = np.abs(z_tri - z[rem[m]]) <= rel_tol * z_tri + abs_tol
    sel = rem[m][agree]
    parts.append((sel, np.einsum("nk,nkc->nc", wts[agree], rgb[pix[agree]]).astype(np.float32)))
    done[sel] = True
  if not parts:
    return none
  if len(parts) == 1:
    sel, colours = parts[0]
  else:
    sel, colours = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    order = np.argsort(sel)
    sel, colours = sel[order], colours[order]
  return idx[sel], colours


def render_colour(
  depth: np.ndarray,
  depth_valid: np.ndarray,
  hit_label: np.ndarray,
  K: np.ndarray,
  target_pose: np.ndarray,
  views: list[ColourView],
  view_from_target,
  rel_tol: float,
  abs_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
  """((H, W, 3) float32 target colours, 0 where invalid; (H, W) bool rgb_valid).

  `views` are asked in order, each for the pixels no earlier view coloured;
  `view_from_target(i, label)` is the (4, 4) world transform taking the target-time world
  point of an object back to where it was in views[i] (None: that view has no colour of it).
  """
  shape = depth.shape
  rgb = np.zeros(shape + (3,), np.float32)
  rgb_valid = np.zeros(shape, bool)
  todo = np.flatnonzero(depth_valid)
  if not len(todo) or not views:
    return rgb, rgb_valid
  labels = hit_label.reshape(-1)[todo]
  order = np.argsort(labels, kind="stable")  # one slice per label
  todo, labels = todo[order], labels[order]
  cam_t = pixel_rays(shape, K).reshape(-1, 3)[todo] * depth.reshape(-1)[todo, None].astype(np.float64)
  out_rgb, out_valid = rgb.reshape(-1, 3).view(_RGB_ROW).reshape(-1), rgb_valid.reshape(-1)
  for i, view in enumerate(views):
    if not len(todo):
      break
    camera_from_world = np.linalg.inv(view.pose)
    cam = np.full(cam_t.shape, np.nan)  # NaN: not in this view (its z > 0 test fails)
    present, starts = np.unique(labels, return_index=True)
    ends = np.append(starts[1:], len(labels))
    for label, start, end in zip(present.tolist(), starts, ends):
      back = view_from_target(i, label) if label in view.labels else None
      if back is None:
        continue
      A = camera_from_world @ back @ target_pose  # target camera -> view camera
      cam[start:end] = rotate(cam_t[start:end], A[:3, :3]) + A[:3, 3]
    seen, colour = sample_view(view, cam, labels, rel_tol, abs_tol)
    out_rgb[todo[seen]] = (
      np.ascontiguousarray(colour).view(_RGB_ROW).reshape(-1)
    )  # rows of 12 bytes: a 1-D scatter (rgb[pixels] = is slower)
    out_valid[todo[seen]] = True
    keep = np.ones(len(todo), bool)
    keep[seen] = False
    todo, cam_t, labels = todo[keep], cam_t[keep], labels[keep]
  return rgb, rgb_valid
