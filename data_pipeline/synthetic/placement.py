"""Objects on the floor (world z up, floor at z = 0): free spots by rejection sampling, resting poses."""

from __future__ import annotations

import numpy as np
import trimesh


def free_spot(
  rng: np.random.Generator,
  footprints,
  radius: float,
  spread: float,
  *,
  centre=(0.0, 0.0),
  margin: float = 0.02,
  tries: int = 100,
) -> np.ndarray:
  """A floor (x, y) within `spread` of `centre` whose bounding circle clears every (xy, r) of
  `footprints` by `margin`; the last draw when none of `tries` does (crowded floors overlap)."""
  for _ in range(tries):
    xy = np.asarray(centre) + rng.uniform(-spread, spread, size=2)
    if all(np.linalg.norm(xy - c) > radius + r + margin for c, r in footprints):
      return xy
  return xy


def resting_pose(mesh: trimesh.Trimesh, R: np.ndarray, xy, lift: float = 0.0) -> np.ndarray:
  """World-from-object with rotation R at floor position xy, its lowest vertex `lift` above the floor."""
  pose = np.eye(4)
  pose[:3, :3] = R
  pose[:3, 3] = [xy[0], xy[1], -(mesh.vertices @ R.T)[:, 2].min() + lift]
  return pose
