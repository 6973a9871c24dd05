"""Pinhole intrinsics and camera trajectories (world z-up; cameras in OpenCV axes)."""

from __future__ import annotations

import numpy as np

from data_pipeline.synthetic.config import TRAJECTORIES, SyntheticConfig

WORLD_UP = np.array([0.0, 0.0, 1.0])
SCENE_CENTRE = np.array([0.0, 0.0, 0.4])  # cameras look at the object cluster around here


def intrinsics(size: int, fov_deg: float) -> np.ndarray:
  """K for a square image; pixel (row i, col j) has its centre at (x=j, y=i)."""
  f = 0.5 * size / np.tan(np.deg2rad(fov_deg) / 2)
  c = (size - 1) / 2.0
  return np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
  """World-from-camera pose with OpenCV axes (x right, y down, z towards `target`)."""
  z = target - eye
  z = z / np.linalg.norm(z)
  x = np.cross(z, WORLD_UP)
  x = x / np.linalg.norm(x)
  y = np.cross(z, x)
  pose = np.eye(4)
  pose[:3, :3] = np.stack([x, y, z], axis=1)
  pose[:3, 3] = eye
  return pose


def _rot_z(angle: float) -> np.ndarray:
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def sample_trajectory(rng: np.random.Generator, frames: int, probs, centre: np.ndarray):
  """(kind, poses (T, 4, 4)) for a camera that looks at the object cluster near `centre`."""
  kind = TRAJECTORIES[rng.choice(len(TRAJECTORIES), p=np.asarray(probs))]
  radius = rng.uniform(2.8, 4.2)
  azimuth = rng.uniform(0, 2 * np.pi)
  eye0 = centre + np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), 0.0])
  eye0[2] = rng.uniform(1.2, 2.3)
  target0 = centre + rng.normal(scale=0.2, size=3) * np.array([1, 1, 0.5])
  fwd = (target0 - eye0) / np.linalg.norm(target0 - eye0)
  sign = rng.choice([-1.0, 1.0])
  # Per-frame rates; each trajectory uses the ones it needs.
  pan_rate = sign * np.deg2rad(rng.uniform(1.5, 3.0))
  orbit_rate = sign * np.deg2rad(rng.uniform(1.5, 5.0))
  dolly_speed = rng.uniform(0.05, 0.12)
  radial, lift = rng.uniform(-0.08, 0.08), rng.uniform(-0.04, 0.04)
  drift = rng.normal(scale=0.03, size=3)

  poses = []
  for t in range(frames):
    eye, target = eye0, target0
    if kind == "pan":  # rotate the view direction about the camera's vertical axis
      target = eye0 + _rot_z(pan_rate * t) @ (target0 - eye0)
    elif kind == "dolly":  # translate along the initial view direction
      eye, target = eye0 + dolly_speed * t * fwd, target0 + dolly_speed * t * fwd
    elif kind == "orbit":  # circle the scene centre at constant height, looking at it
      eye = centre + _rot_z(orbit_rate * t) @ (eye0 - centre)
    elif kind == "mixed":  # orbit + change of radius and height + drifting target
      offset = _rot_z(orbit_rate * t) @ (eye0 - centre)
      offset[:2] *= 1 + radial * t / radius
      eye = centre + offset + np.array([0.0, 0.0, lift * t])
      target = target0 + drift * t
    poses.append(look_at(eye, target))
  return kind, np.stack(poses)


def sample_view(rng: np.random.Generator, cfg: SyntheticConfig, zoom: float | None = None) -> dict:
  """A clip's view: {trajectory, camera_poses (T, 4, 4), K, light_direction (3,) unit, light_intensity},
  the SyntheticScene fields of that name. zoom: camera positions pulled towards SCENE_CENTRE by
  this factor (same view directions); None leaves them as sampled."""
  kind, poses = sample_trajectory(rng, cfg.frames, cfg.trajectory_probs, SCENE_CENTRE)
  if zoom is not None:
    poses[:, :3, 3] = SCENE_CENTRE + zoom * (poses[:, :3, 3] - SCENE_CENTRE)
  K = intrinsics(cfg.size, rng.uniform(*cfg.fov_deg))
  light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), -1.0])
  return {
    "trajectory": kind,
    "camera_poses": poses,
    "K": K,
    "light_direction": light / np.linalg.norm(light),
    "light_intensity": float(rng.uniform(2.0, 4.0)),
  }
