"""One object's rigid motion from where its points land: the SE(3) that best explains a flow.

    T = fit_object_motion(points, pixels, K, target_pose)

points: (N, 3) world points of one object in the source frame (its back-projected source depth);
pixels: (N, 2) where each lands in the target image (source pixel + a flow, e.g. the one Psi
samples for an object of unknown motion). T is the world-frame motion source -> target, in the
`motions` convention of docs/design.md §3, so Gamma can render the object with it.

Robust Gauss-Newton on the reprojection error: Cauchy weights (scale `scale_px`) so a minority of
stray flow vectors does not pull the fit, the rotation about the points' centroid (well
conditioned for a small object far from the world origin), starting from the identity (the object
still in the world) unless `init` says otherwise; each step is halved until the robust cost falls
(a point that lands behind the target camera costs as much as a far outlier).
"""

from __future__ import annotations

import numpy as np

from geometry import validation


def _skew(v: np.ndarray) -> np.ndarray:
  """(N, 3) -> (N, 3, 3) cross-product matrices."""
  z = np.zeros(len(v))
  return np.stack(
    [np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1), np.stack([-v[:, 1], v[:, 0], z], -1)],
    axis=1,
  )


def _exp_so3(w: np.ndarray) -> np.ndarray:
  theta = float(np.linalg.norm(w))
  if theta < 1e-12:
    return np.eye(3)
  k = _skew((w / theta)[None])[0]
  return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def fit_object_motion(
  points,
  pixels,
  K,
  target_pose,
  *,
  scale_px: float = 2.0,
  iters: int = 30,
  init=None,
) -> np.ndarray:
  """(4, 4) world-frame SE(3) moving `points` (N, 3) so the target camera (K, world-from-camera
  `target_pose`) sees them at `pixels` (N, 2; x = column, y = row); see the module docstring."""
  points = np.asarray(points, np.float64)
  pixels = np.asarray(pixels, np.float64)
  if points.ndim != 2 or points.shape[1] != 3 or pixels.shape != (len(points), 2):
    raise ValueError(f"points (N, 3) and pixels (N, 2), got {points.shape} and {pixels.shape}")
  if len(points) < 3:
    raise ValueError(f"a rigid motion needs at least 3 points, got {len(points)}")
  if not (np.all(np.isfinite(points)) and np.all(np.isfinite(pixels))):
    raise ValueError("points and pixels must be finite")
  K = validation.check_intrinsics(K)
  cam_from_world = np.linalg.inv(validation.check_se3("target_pose", target_pose))
  scale_px = validation.check_positive("scale_px", scale_px)
  init = np.eye(4) if init is None else validation.check_se3("init", init)

  centroid = points.mean(axis=0)
  offsets = points - centroid
  cam_rotation = cam_from_world[:3, :3]

  def project(rotation, translation):
    """-> rotated offsets, pixels, depth in the target camera, in-front mask."""
    rotated = offsets @ rotation.T
    cam = (rotated + centroid + translation) @ cam_rotation.T + cam_from_world[:3, 3]
    homog = cam @ K.T
    front = homog[:, 2] > 1e-9
    z = np.where(front, homog[:, 2], 1.0)
    return rotated, homog[:, :2] / z[:, None], z, front

  def cost(uv, front):  # Cauchy; a point behind the camera costs as much as one 1000 scales off
    e = np.where(front, np.linalg.norm(uv - pixels, axis=1), 1000.0 * scale_px)
    return float(np.sum(np.log1p((e / scale_px) ** 2)))

  rotation = init[:3, :3]
  translation = init[:3, :3] @ centroid + init[:3, 3] - centroid  # T(X) = R (X - c) + c + t
  rotated, uv, z, front = project(rotation, translation)
  if not front.any():
    raise ValueError("no point lands in front of the target camera")
  current = cost(uv, front)
  for _ in range(iters):
    residual = np.where(front[:, None], uv - pixels, 0.0)
    weight = np.where(front, 1.0 / (1.0 + (np.linalg.norm(residual, axis=1) / scale_px) ** 2), 0.0)
    # d uv / d cam = (K[:2] - uv K[2]) / z; d cam / d moved = R_cw; d moved / d (w, t) = [-[Y]x | I]
    d_uv = (K[None, :2, :] - uv[:, :, None] * K[None, 2:3, :]) / z[:, None, None]
    d_moved = np.concatenate([-_skew(rotated), np.broadcast_to(np.eye(3), (len(points), 3, 3))], axis=2)
    J = np.einsum("nij,jk,nkl->nil", d_uv, cam_rotation, d_moved)
    A = np.einsum("n,nai,naj->ij", weight, J, J)
    b = np.einsum("n,nai,na->i", weight, J, residual)
    step = -np.linalg.lstsq(A, b, rcond=None)[0]
    for _ in range(12):  # backtrack: Psi's flow can be far from any rigid motion
      trial_rotation, trial_translation = _exp_so3(step[:3]) @ rotation, translation + step[3:]
      trial = project(trial_rotation, trial_translation)
      trial_cost = cost(trial[1], trial[3])
      if trial_cost <= current:
        break
      step = step / 2
    else:
      break  # no step lowers the cost: a (local) minimum
    rotation, translation, current = trial_rotation, trial_translation, trial_cost
    rotated, uv, z, front = trial
    if np.linalg.norm(step) < 1e-10:
      break
  out = np.eye(4)
  out[:3, :3] = rotation
  out[:3, 3] = centroid + translation - rotation @ centroid
  return out
