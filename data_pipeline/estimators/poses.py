"""Camera poses for clips without them: `estimator(rgb (T, H, W, 3), K) -> (poses (T, 4, 4), K)`.

`ColmapPoses` runs pycolmap's incremental structure from motion (SIFT, exhaustive matching,
one shared pinhole camera started from K) on the clip's frames in a temporary folder. COLMAP
poses are camera-from-world with OpenCV axes; they are inverted to world-from-camera. COLMAP
puts pixel centres at +0.5, the project at integers: K is shifted both ways. The unit is
COLMAP's arbitrary one, which depth normalisation then fixes. Every frame must register,
or the clip is reported with the frames that did not.

Needs the `estimators` extra (pycolmap).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Protocol

import numpy as np
from PIL import Image


class PoseEstimator(Protocol):
  name: str

  def __call__(self, rgb: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class PoseEstimationError(ValueError):
  pass


def _matrix(rigid) -> np.ndarray:
  m = rigid.matrix() if callable(getattr(rigid, "matrix", None)) else np.asarray(rigid.matrix)
  out = np.eye(4)
  out[:3] = np.asarray(m, np.float64)[:3]
  return out


@dataclasses.dataclass
class ColmapPoses:
  refine_intrinsics: bool = False  # True: let bundle adjustment refine the focal length (K assumed)
  min_matches: int = 15
  name: str = "colmap"

  def __call__(self, rgb: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    try:
      import pycolmap
    except ImportError as e:
      raise ImportError("pose estimation needs pycolmap: pip install -e '.[estimators]'") from e
    T, h, w = rgb.shape[:3]
    with tempfile.TemporaryDirectory(prefix="p3sim-colmap-") as tmp:
      images, db, out = os.path.join(tmp, "images"), os.path.join(tmp, "db.db"), os.path.join(tmp, "sparse")
      os.makedirs(images)
      os.makedirs(out)
      names = [f"{t:06d}.png" for t in range(T)]
      for name, frame in zip(names, rgb):
        Image.fromarray(np.round(np.clip(frame, 0, 1) * 255).astype(np.uint8)).save(os.path.join(images, name))
      reader = pycolmap.ImageReaderOptions()
      reader.camera_model = "PINHOLE"
      reader.camera_params = ",".join(str(v) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
      pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
      pycolmap.match_exhaustive(db)
      opts = pycolmap.IncrementalPipelineOptions()
      opts.min_num_matches = self.min_matches
      opts.ba_refine_focal_length = self.refine_intrinsics
      opts.ba_refine_principal_point = False
      opts.ba_refine_extra_params = False
      opts.random_seed = 0
      opts.num_threads = 1
      maps = pycolmap.incremental_mapping(db, images, out, opts)
      if not maps:
        raise PoseEstimationError(f"COLMAP reconstructed nothing from {T} frames (too little texture or motion?)")
      rec = max(maps.values(), key=lambda r: r.num_reg_images())
      by_name = {img.name: img for img in rec.images.values() if img.has_pose}
      missing = [t for t, n in enumerate(names) if n not in by_name]
      if missing:
        raise PoseEstimationError(f"COLMAP registered {T - len(missing)}/{T} frames; frames {missing} did not register")
      poses = np.stack([np.linalg.inv(_matrix(by_name[n].cam_from_world())) for n in names])
      cam = rec.cameras[by_name[names[0]].camera_id]
      K_out = np.asarray(cam.calibration_matrix(), np.float64).copy()
      K_out[0, 2] -= 0.5
      K_out[1, 2] -= 0.5
    return poses, K_out


def make_pose_estimator(spec: str) -> PoseEstimator | None:
  """'' / 'none' -> None; 'colmap'; 'module.path:factory'."""
  if spec in ("", "none"):
    return None
  if spec == "colmap":
    return ColmapPoses()
  if ":" in spec:
    from data_pipeline.estimators.flow import resolve_factory

    return resolve_factory(spec)()
  raise ValueError(f"unknown pose estimator {spec!r} (known: 'colmap', 'module.path:factory', 'none')")
