"""Tiny datasets in each public layout, rendered from one analytic scene (not a test module).

The scene is a textured, tilted plane in an OpenCV world seen by a moving pinhole camera.
Each writer stores the same cameras in its dataset's own convention (RealEstate10K
normalised intrinsics + camera-from-world, CO3D PyTorch3D NDC cameras + float16 depth PNGs,
nerfstudio OpenGL camera-to-world + millimetre depth PNGs, a video + poses file), so a
converter that gets an axis, a transpose or half a pixel wrong fails `render_error`.
"""

from __future__ import annotations

import gzip
import json
import os

import numpy as np
from PIL import Image

H, W = 48, 72  # source resolution (not square: the converters crop)
K_SRC = np.array([[60.0, 0, 35.5], [0, 62.0, 23.0], [0, 0, 1]])
PLANE_N = np.array([0.0, 0.3, 1.0]) / np.linalg.norm([0.0, 0.3, 1.0])
PLANE_D = 3.0
GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def rot_y(deg: float) -> np.ndarray:
  a = np.radians(deg)
  return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def camera_poses(n: int = 6) -> np.ndarray:
  """World-from-camera (OpenCV) poses: a sideways move with a slow turn."""
  out = []
  for i in range(n):
    T = np.eye(4)
    T[:3, :3] = rot_y(1.5 * i)
    T[:3, 3] = [0.06 * i, -0.02 * i, 0.04 * i]
    out.append(T)
  return np.stack(out)


def texture(X: np.ndarray) -> np.ndarray:
  x, y = X[..., 0], X[..., 1]
  return np.stack(
    [
      0.5 + 0.4 * np.sin(2 * np.pi * (1.3 * x + 0.4 * y)),
      0.5 + 0.4 * np.sin(2 * np.pi * (0.5 * x - 1.1 * y) + 1.0),
      0.5 + 0.3 * np.cos(2 * np.pi * (0.9 * x + 0.9 * y)),
    ],
    -1,
  )


def render(T_wc: np.ndarray, K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
  """(rgb (h, w, 3) float32, z-depth (h, w) float32) of the plane, pixel centres at integers."""
  cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
  rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols)], -1)
  d = rays @ T_wc[:3, :3].T
  c = T_wc[:3, 3]
  t = (PLANE_D - PLANE_N @ c) / (d @ PLANE_N)  # camera z-depth (rays have z = 1)
  X = c + t[..., None] * d
  return texture(X).astype(np.float32), t.astype(np.float32)


def to_png(path: str, rgb: np.ndarray) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  Image.fromarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)).save(path)


def render_error(clip, scale: float = 1.0) -> float:
  """Mean |clip frame - the scene rendered at the clip's K and pose (translation * scale)|."""
  errs = []
  for t in range(clip.num_frames):
    T = clip.poses[t].copy()
    T[:3, 3] *= scale
    rgb, _ = render(T, clip.K, *clip.size)
    errs.append(np.abs(clip.rgb[t] - rgb).mean())
  return float(np.mean(errs))


# --- RealEstate10K -----------------------------------------------------------------------


def write_re10k(root: str, seq: str = "seq_a", n: int = 6, split: str = "train") -> str:
  poses = camera_poses(n)
  lines = [f"https://www.youtube.com/watch?v={seq}"]
  for i, T in enumerate(poses):
    ts = 1000000 + 33366 * i
    rgb, _ = render(T, K_SRC, H, W)
    to_png(os.path.join(root, "frames", seq, f"{ts}.png"), rgb)
    fx, fy = K_SRC[0, 0] / W, K_SRC[1, 1] / H
    cx, cy = (K_SRC[0, 2] + 0.5) / W, (K_SRC[1, 2] + 0.5) / H
    w2c = np.linalg.inv(T)[:3].reshape(-1)
    lines.append(" ".join(str(v) for v in [ts, fx, fy, cx, cy, 0.0, 0.0, *w2c]))
  path = os.path.join(root, split, f"{seq}.txt")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")
  return path


# --- CO3D v2 -----------------------------------------------------------------------------

_P3D = np.diag([-1.0, -1.0, 1.0])


def write_co3d(root: str, category: str = "teddybear", seqs=("101_1_1",), n: int = 6, depth_scale: float = 2.0):
  records = []
  for seq in seqs:
    for i, T in enumerate(camera_poses(n)):
      rgb, depth = render(T, K_SRC, H, W)
      base = f"{category}/{seq}"
      img = f"{base}/images/frame{i + 1:06d}.jpg"
      Image.fromarray(np.round(rgb * 255).astype(np.uint8)).save(_mk(root, img), quality=97)
      dpath = f"{base}/depths/frame{i + 1:06d}.jpg.geometric.png"
      stored = (depth / depth_scale).astype(np.float16).view(np.uint16)
      Image.fromarray(stored).save(_mk(root, dpath))
      dmask = f"{base}/depth_masks/frame{i + 1:06d}.png"
      Image.fromarray(np.full((H, W), 255, np.uint8)).save(_mk(root, dmask))
      mask = f"{base}/masks/frame{i + 1:06d}.png"
      m = np.zeros((H, W), np.uint8)
      m[10:30, 20:50] = 255
      Image.fromarray(m).save(_mk(root, mask))
      cam_from_world = np.linalg.inv(T)
      R_p3d = (_P3D @ cam_from_world[:3, :3]).T
      T_p3d = _P3D @ cam_from_world[:3, 3]
      s_ndc = min(H, W) / 2.0
      half = np.array([W / 2.0, H / 2.0])
      records.append(
        {
          "sequence_name": seq,
          "frame_number": i + 1,
          "frame_timestamp": i / 30.0,
          "image": {"path": img, "size": [H, W]},
          "depth": {"path": dpath, "scale_adjustment": depth_scale, "mask_path": dmask},
          "mask": {"path": mask, "mass": float(m.sum() / 255)},
          "viewpoint": {
            "R": R_p3d.tolist(),
            "T": T_p3d.tolist(),
            "focal_length": [K_SRC[0, 0] / s_ndc, K_SRC[1, 1] / s_ndc],
            "principal_point": ((half - K_SRC[:2, 2]) / s_ndc).tolist(),
            "intrinsics_format": "ndc_isotropic",
          },
          "meta": {"frame_type": "test_known", "frame_splits": ["singlesequence_teddybear_test_0_known"]},
        }
      )
  records = records[::-1]  # not in frame order: the converter sorts
  with gzip.open(_mk(root, f"{category}/frame_annotations.jgz"), "wt") as f:
    json.dump(records, f)
  return os.path.join(root, category)


def _mk(root: str, rel: str) -> str:
  p = os.path.join(root, rel)
  os.makedirs(os.path.dirname(p), exist_ok=True)
  return p


# --- nerfstudio --------------------------------------------------------------------------


def write_nerfstudio(scene: str, n: int = 6, depth: bool = True, distortion: dict | None = None) -> str:
  frames = []
  for i, T in enumerate(camera_poses(n)):
    rgb, z = render(T, K_SRC, H, W)
    fp = f"images/frame_{i:05d}.png"
    to_png(os.path.join(scene, fp), rgb)
    fr = {"file_path": fp, "transform_matrix": (T @ GL_FLIP).tolist()}
    if depth:
      dp = f"depths/frame_{i:05d}.png"
      os.makedirs(os.path.join(scene, "depths"), exist_ok=True)
      Image.fromarray(np.round(z * 1000).astype(np.uint16)).save(os.path.join(scene, dp))
      fr["depth_file_path"] = dp
    frames.append(fr)
  meta = {
    "camera_model": "OPENCV",
    "fl_x": K_SRC[0, 0],
    "fl_y": K_SRC[1, 1],
    "cx": K_SRC[0, 2] + 0.5,
    "cy": K_SRC[1, 2] + 0.5,
    "w": W,
    "h": H,
    **(distortion or {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}),
    "frames": frames[::-1],
  }
  with open(_mk(scene, "transforms.json"), "w") as f:
    json.dump(meta, f)
  return scene


# --- video / image folder ----------------------------------------------------------------


def write_poses_file(path: str, poses: np.ndarray, rows: int = 12) -> None:
  with open(path, "w") as f:
    f.write("# world-from-camera, OpenCV axes\n")
    for T in poses:
      f.write(" ".join(f"{v:.9f}" for v in T[: rows // 4].reshape(-1)) + "\n")


def write_intrinsics(path: str) -> None:
  with open(path, "w") as f:
    f.write(f"{K_SRC[0, 0]} {K_SRC[1, 1]} {K_SRC[0, 2]} {K_SRC[1, 2]}\n")


def write_image_folder(folder: str, n: int = 6, poses: bool = True) -> str:
  for i, T in enumerate(camera_poses(n)):
    to_png(os.path.join(folder, f"{i:04d}.png"), render(T, K_SRC, H, W)[0])
  if poses:
    write_poses_file(os.path.join(folder, "poses.txt"), camera_poses(n))
  write_intrinsics(os.path.join(folder, "intrinsics.txt"))
  return folder


def write_video(path: str, n: int = 6, poses: bool = True) -> str:
  import cv2

  os.makedirs(os.path.dirname(path), exist_ok=True)
  vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
  assert vw.isOpened(), "OpenCV cannot write MJPG here"
  for T in camera_poses(n):
    rgb = render(T, K_SRC, H, W)[0]
    vw.write(cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
  vw.release()
  stem = os.path.splitext(path)[0]
  if poses:
    write_poses_file(stem + ".poses.txt", camera_poses(n), rows=16)
  write_intrinsics(stem + ".intrinsics.txt")
  return path
