"""A frame the simulator reasons about (observed or predicted), and the checks on it.

Every array follows docs/design.md §3: rgb float32 in [0, 1] (H, W, 3), z-depth (H, W)
(0, NaN or +inf = no measurement; stored as 0), K (3, 3) pixels, pose world-from-camera (OpenCV), seg int labels
(0 = background). Errors are ValueErrors that name the argument.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry import validation


@dataclasses.dataclass(frozen=True)
class Frame:
  rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
  depth: np.ndarray  # (H, W) float32 z-depth, 0 = no measurement
  K: np.ndarray  # (3, 3) float64
  pose: np.ndarray  # (4, 4) float64 world-from-camera
  seg: np.ndarray | None = None  # (H, W) int32 labels

  @property
  def size(self) -> tuple[int, int]:
    return self.rgb.shape[0], self.rgb.shape[1]


def check_frame(rgb, depth, K, pose, seg=None, *, size: int | None = None, name: str = "source") -> Frame:
  """Validated Frame; `size`: the model's square resolution (H == W == size required)."""
  rgb = np.asarray(rgb)
  if rgb.ndim != 3 or rgb.shape[-1] != 3:
    raise ValueError(f"{name} rgb must be (H, W, 3), got shape {rgb.shape}")
  problem = validation.rgb_problem(rgb)
  if problem:
    raise ValueError(f"{name} rgb {problem}")
  h, w = rgb.shape[:2]
  if size is not None and (h, w) != (size, size):
    raise ValueError(f"{name} rgb is {h}x{w}; the model works at {size}x{size} (resize first, scaling K with it)")
  if depth is None:
    raise ValueError(f"{name} depth is required (z-depth, 0 = no measurement)")
  depth_arr = np.asarray(depth)
  if depth_arr.shape != (h, w):
    raise ValueError(f"{name} depth must be (H, W) = {(h, w)} like rgb, got shape {depth_arr.shape}")
  depth_arr, _ = validation.check_depth(depth_arr, name=f"{name} depth")
  K = validation.check_intrinsics(K)
  pose = validation.check_se3(f"{name} pose", pose)
  if seg is not None:
    seg = validation.check_seg(seg, (h, w)).astype(np.int32)
  return Frame(rgb.astype(np.float32), depth_arr, K, pose, seg)


def check_motions(motions, name: str = "motions"):
  """{int label: SE(3)} or None; a non-SE(3) motion is a ValueError naming its label."""
  return validation.check_motions(motions, name)


def compose_motions(earlier: dict | None, later: dict | None) -> dict | None:
  """World motions over two consecutive spans ({label: SE(3)}, absent labels unknown; None: a
  static scene) -> over both: a label's motion is known only where it is known in both."""
  if later is None:
    return earlier
  if earlier is None:
    return dict(later)
  return {label: later[label] @ m for label, m in earlier.items() if label in later}
