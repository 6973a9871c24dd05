"""Forward warping with z-buffered bilinear splatting (NumPy): the geometric floor.

Every source pixel with depth is lifted to 3D, moved by its object's world-frame motion,
projected into the target camera and splatted onto its four neighbouring pixels with
bilinear weights. A soft z-buffer keeps, per target pixel, only contributions within
`z_tol` (relative) of the nearest confident surface, so occluded surfaces never bleed
through. Pixels that receive too little weight are holes: left empty, filled from the
nearest non-hole pixel ("nearest"), or filled along the row from whichever side's nearest
non-hole pixel is farther away ("background": what a camera or object move reveals is,
almost always, the surface behind the occluder).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

FILLS = ("none", "nearest", "background")


def _background_source(holes: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """For every pixel, (row, col) of the pixel to copy: itself if not a hole, else the
  deeper of the nearest non-hole pixels to its left and right in the same row; rows with
  no non-hole pixel on either side fall back to the nearest non-hole pixel overall."""
  H, W = holes.shape
  cols = np.broadcast_to(np.arange(W), (H, W))
  left = np.maximum.accumulate(np.where(holes, -1, cols), axis=1)
  right = np.minimum.accumulate(np.where(holes, W, cols)[:, ::-1], axis=1)[:, ::-1]
  rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
  dl = np.where(left >= 0, depth[rows, np.clip(left, 0, W - 1)], -np.inf)
  dr = np.where(right < W, depth[rows, np.clip(right, 0, W - 1)], -np.inf)
  src = np.where(dl >= dr, left, right)
  none = (left < 0) & (right >= W)
  ri, ci = ndimage.distance_transform_edt(holes, return_indices=True)[1]
  return np.where(none, ri, rows), np.where(none, ci, np.clip(src, 0, W - 1))


@dataclasses.dataclass
class WarpResult:
  rgb: np.ndarray  # (H, W, 3) float32; holes are 0 unless filled
  depth: np.ndarray  # (H, W) float32 z-depth in the target camera, 0 at holes
  seg: np.ndarray | None  # (H, W) int32 labels carried along (0 at holes)
  holes: np.ndarray  # (H, W) bool: no source pixel landed here


def _lift(depth, K, T_wc):
  H, W = depth.shape
  ii, jj = np.mgrid[0:H, 0:W]
  pix = np.stack([jj, ii, np.ones_like(ii)], -1).reshape(-1, 3).astype(np.float64)
  z = depth.reshape(-1).astype(np.float64)
  cam = (pix @ np.linalg.inv(K).T) * z[:, None]
  return cam @ T_wc[:3, :3].T + T_wc[:3, 3]


def forward_warp(
  rgb: np.ndarray,
  depth: np.ndarray,
  K: np.ndarray,
  source_poses: np.ndarray,
  target_pose: np.ndarray,
  seg: np.ndarray | None = None,
  motions: dict[int, np.ndarray] | None = None,
  out_hw: tuple[int, int] | None = None,
  fill: str = "none",
  z_tol: float = 0.03,
  min_weight: float = 0.05,
) -> WarpResult:
  """Warp source view(s) into the target camera.

  rgb (V, H, W, 3), depth (V, H, W) z-depth (0 / non-finite = unknown), K (3, 3),
  source_poses (V, 4, 4) and target_pose (4, 4) world-from-camera. `seg` (H, W) labels of
  view 0 select each pixel's motion from `motions` ({label: 4x4 world SE(3)}); labels with
  unknown motion (absent from the dict) are treated as static. fill: "none" | "nearest" |
  "background".
  """
  if fill not in FILLS:
    raise ValueError(f"forward_warp: fill must be one of {FILLS}, got {fill!r}")
  rgb, depth = np.asarray(rgb), np.asarray(depth)
  if rgb.ndim == 3:
    rgb, depth = rgb[None], depth[None]
  V, H, W, _ = rgb.shape
  source_poses = np.asarray(source_poses, np.float64).reshape(-1, 4, 4)
  if depth.shape != (V, H, W) or source_poses.shape[0] != V:
    raise ValueError(f"forward_warp: depth {depth.shape} / poses {source_poses.shape} do not match rgb {rgb.shape}")
  Ho, Wo = out_hw or (H, W)
  T_cw = np.linalg.inv(target_pose)

  pts, cols, labels = [], [], []
  for v in range(V):
    d = np.where(np.isfinite(depth[v]) & (depth[v] > 0), depth[v], 0.0)
    X = _lift(d, K, source_poses[v])
    lab = (seg.reshape(-1) if (seg is not None and v == 0) else np.zeros(H * W, np.int32)).astype(np.int32)
    if motions is not None and seg is not None and v == 0:
      for label in np.unique(lab):
        m = motions.get(int(label))
        if m is None:
          continue
        sel = lab == label
        X[sel] = X[sel] @ m[:3, :3].T + m[:3, 3]
    ok = d.reshape(-1) > 0
    pts.append(X[ok])
    cols.append(rgb[v].reshape(-1, 3)[ok])
    labels.append(lab[ok])
  X, C, L = np.concatenate(pts), np.concatenate(cols), np.concatenate(labels)

  Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
  z = Xc[:, 2]
  front = z > 1e-6
  Xc, C, L, z = Xc[front], C[front], L[front], z[front]
  uv = (Xc @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
  return splat(uv, z, C, L if seg is not None else None, (Ho, Wo), fill=fill, z_tol=z_tol, min_weight=min_weight)


def flow_warp(
  rgb: np.ndarray,
  depth: np.ndarray,
  flow: np.ndarray,
  select: np.ndarray | None = None,
  z_tol: float = 0.03,
  min_weight: float = 0.05,
) -> WarpResult:
  """Carry source pixels along a 2D flow: pixel (x, y) lands at (x, y) + flow[y, x].

  rgb (H, W, 3), depth (H, W) z-depth of the source (orders the splats: the nearer surface
  wins; 0 / non-finite = no pixel), flow (H, W, 2) source grid in pixels, select (H, W)
  bool: which pixels to carry (default all with depth). The result's depth is the carried
  pixels' source depth (a 2D flow says nothing of the depth they arrive at).
  """
  rgb, depth, flow = np.asarray(rgb), np.asarray(depth), np.asarray(flow)
  H, W = depth.shape
  if rgb.shape != (H, W, 3) or flow.shape != (H, W, 2):
    raise ValueError(
      f"flow_warp: rgb {rgb.shape} and flow {flow.shape} must be (H, W, 3) and (H, W, 2), depth {depth.shape}"
    )
  ok = np.isfinite(depth) & (depth > 0) & np.all(np.isfinite(flow), axis=-1)
  if select is not None:
    ok &= np.asarray(select, bool)
  rows, cols = np.nonzero(ok)
  uv = np.stack([cols + flow[rows, cols, 0], rows + flow[rows, cols, 1]], -1).astype(np.float64)
  return splat(
    uv, depth[rows, cols].astype(np.float64), rgb[rows, cols], None, (H, W), z_tol=z_tol, min_weight=min_weight
  )


def splat(
  uv: np.ndarray,
  z: np.ndarray,
  C: np.ndarray,
  L: np.ndarray | None,
  hw: tuple[int, int],
  *,
  fill: str = "none",
  z_tol: float = 0.03,
  min_weight: float = 0.05,
) -> WarpResult:
  """Points at image positions uv (N, 2) with depth z (N,), colours C (N, 3) and labels L
  (N,) or None, splatted bilinearly onto an (H, W) image behind a soft z-buffer."""
  Ho, Wo = hw
  with_labels = L is not None
  if not with_labels:
    L = np.zeros(len(z), np.int32)
  x0, y0 = np.floor(uv[:, 0]), np.floor(uv[:, 1])
  fx, fy = uv[:, 0] - x0, uv[:, 1] - y0

  idx, w, zz, cc, ll = [], [], [], [], []
  for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
    xi, yi = (x0 + dx).astype(np.int64), (y0 + dy).astype(np.int64)
    inside = (xi >= 0) & (xi < Wo) & (yi >= 0) & (yi < Ho) & (wt > 1e-6)
    idx.append(yi[inside] * Wo + xi[inside])
    w.append(wt[inside])
    zz.append(z[inside])
    cc.append(C[inside])
    ll.append(L[inside])
  idx, w, zz, cc, ll = map(np.concatenate, (idx, w, zz, cc, ll))

  n = Ho * Wo
  # Nearest confident surface per pixel: faint splats (image-plane neighbours of a point
  # that lands mostly elsewhere) must not occlude a surface that lands squarely here.
  zmin = np.full(n, np.inf)
  conf = w >= 0.25
  np.minimum.at(zmin, idx[conf], zz[conf])
  np.minimum.at(zmin, idx[~conf & ~np.isfinite(zmin[idx])], zz[~conf & ~np.isfinite(zmin[idx])])
  keep = zz <= zmin[idx] * (1 + z_tol)
  idx, w, zz, cc, ll = idx[keep], w[keep], zz[keep], cc[keep], ll[keep]

  wsum = np.bincount(idx, w, n)
  out = np.stack([np.bincount(idx, w * cc[:, c], n) for c in range(3)], -1)
  dsum = np.bincount(idx, w * zz, n)
  holes = wsum < min_weight
  safe = np.maximum(wsum, 1e-12)
  out = np.where(holes[:, None], 0.0, out / safe[:, None])
  dep = np.where(holes, 0.0, dsum / safe)
  lab_out = None
  if with_labels:
    wmax = np.zeros(n)
    np.maximum.at(wmax, idx, w)
    best = w >= wmax[idx]
    lab_out = np.zeros(n, np.int32)
    lab_out[idx[best]] = ll[best]
    lab_out[holes] = 0
    lab_out = lab_out.reshape(Ho, Wo)
  out, dep, holes = out.reshape(Ho, Wo, 3), dep.reshape(Ho, Wo), holes.reshape(Ho, Wo)
  if fill != "none" and holes.any() and not holes.all():
    ri, ci = (
      _background_source(holes, dep)
      if fill == "background"
      else ndimage.distance_transform_edt(holes, return_indices=True)[1]
    )
    out = out[ri, ci]
    if lab_out is not None:
      lab_out = lab_out[ri, ci]
  return WarpResult(np.clip(out, 0, 1).astype(np.float32), dep.astype(np.float32), lab_out, holes)
