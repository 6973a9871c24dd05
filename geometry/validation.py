"""The validity contract of the project (docs/validity.md), in one module.

Every public entry point that takes images, depth, intrinsics, poses or flow (the clip
loader, the codecs' encode, the simulator's frames, Gamma and mu) checks its inputs here.
The `*_problem` functions say what is wrong (or None) and each part raises its own error
type with the message; the `check_*` functions raise ValueError naming the argument.

Geometry is called at rollout time on model outputs; a silently wrong pose or a depth map
of the wrong shape would give silently wrong conditioning, so every entry point checks.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

SE3_ATOL = 1e-4  # float32 poses composed a few times stay well inside this


def se3_problem(m: np.ndarray, atol: float = SE3_ATOL) -> str | None:
  """What keeps the (..., 4, 4) stack `m` from being rigid transforms, or None if nothing.

  The one SE(3) test of the project: the clip loader, the evaluation's pose readers and the
  geometry entry points all call it and raise their own error types with the message."""
  m = np.asarray(m)
  if m.shape[-2:] != (4, 4):
    return f"expected (..., 4, 4) matrices, got shape {m.shape}"
  if not (np.issubdtype(m.dtype, np.floating) or np.issubdtype(m.dtype, np.integer)):
    return f"must be numeric, got dtype {m.dtype}"
  m = m.astype(np.float64)
  if not np.all(np.isfinite(m)):
    return "contains non-finite values"
  row = np.abs(m[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
  if row > atol:
    return f"not SE(3): last row is not [0, 0, 0, 1] (off by {row:.2e})"
  r = m[..., :3, :3]
  err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(initial=0.0)
  if err > atol:
    return f"not SE(3): rotation is not orthonormal (max |R^T R - I| = {err:.2e})"
  if r.size and np.any(np.linalg.det(r) < 0):
    return "not SE(3): rotation has determinant -1 (a reflection)"
  return None


def check_se3(name: str, transform) -> np.ndarray:
  """(4, 4) float64 rigid transform, or ValueError saying what is wrong with `name`."""
  t = np.asarray(transform)
  if t.shape != (4, 4):
    raise ValueError(f"{name} must be a (4, 4) SE(3) matrix, got shape {t.shape}")
  problem = se3_problem(t)
  if problem:
    raise ValueError(f"{name}: {problem}")
  return t.astype(np.float64)


def intrinsics_problem(K) -> str | None:
  """K: (3, 3), finite, fx > 0 and fy > 0, no skew, last row [0, 0, 1] (the renderer's model)."""
  k = np.asarray(K)
  if k.shape != (3, 3):
    return f"must be (3, 3), got shape {k.shape}"
  if not (np.issubdtype(k.dtype, np.floating) or np.issubdtype(k.dtype, np.integer)):
    return f"must be numeric, got dtype {k.dtype}"
  k = k.astype(np.float64)
  if not np.all(np.isfinite(k)):
    return "has non-finite entries"
  if not (k[0, 0] > 0 and k[1, 1] > 0):
    return f"is singular or flipped: focal lengths fx={k[0, 0]}, fy={k[1, 1]} must be > 0"
  if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0 or k[0, 1] != 0:
    return f"must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k.tolist()}"
  return None


def check_intrinsics(K) -> np.ndarray:
  """(3, 3) float64 pinhole intrinsics without skew (the renderer has none)."""
  problem = intrinsics_problem(K)
  if problem:
    raise ValueError(f"K {problem}")
  return np.asarray(K).astype(np.float64)


def rgb_problem(rgb) -> str | None:
  """Images: float, finite, in [0, 1] (any leading shape; uint8 exists only on disk)."""
  x = np.asarray(rgb)
  if not np.issubdtype(x.dtype, np.floating):
    return f"must be float in [0, 1], got dtype {x.dtype}"
  if not np.all(np.isfinite(x)):
    return "has NaN or infinite values"
  if x.size and (x.min() < 0 or x.max() > 1):
    return f"must lie in [0, 1], got [{x.min():.3g}, {x.max():.3g}]"
  return None


def depth_problem(depth) -> str | None:
  """z-depth: float; 0, NaN and +inf mean "no measurement"; negative values (and -inf) are errors."""
  d = np.asarray(depth)
  if not np.issubdtype(d.dtype, np.floating):
    return f"must be a float array (z-depth), got dtype {d.dtype}"
  negative = d < 0  # NaN compares False: it is "no measurement"
  if np.any(negative):
    return f"has {int(negative.sum())} negative values (min {d[negative].min()}); use 0, NaN or +inf for no measurement"
  return None


def depth_validity(depth) -> np.ndarray:
  """Where a contract-valid depth map holds a measurement (finite and > 0)."""
  d = np.asarray(depth)
  return np.isfinite(d) & (d > 0)


def flow_problem(flow, valid=None) -> str | None:
  """Flow (..., 2) float: finite wherever it is marked valid (everywhere without a mask)."""
  f = np.asarray(flow)
  if f.shape[-1:] != (2,):
    return f"must end in (..., 2) (dx, dy), got shape {f.shape}"
  if not np.issubdtype(f.dtype, np.floating):
    return f"must be float, got dtype {f.dtype}"
  finite = np.all(np.isfinite(f), axis=-1)
  if valid is not None:
    finite = finite | ~np.asarray(valid, bool)
  if not np.all(finite):
    return f"has non-finite values at {int((~finite).sum())} valid pixels"
  return None


def check_depth(depth, name: str = "depth") -> tuple[np.ndarray, np.ndarray]:
  """(float32 depth with invalid entries set to 0, bool validity) for an (H, W) z-depth map."""
  d = np.asarray(depth)
  if d.ndim != 2:
    raise ValueError(f"{name} must be (H, W), got shape {d.shape}")
  if d.shape[0] < 2 or d.shape[1] < 2:
    raise ValueError(f"{name} must be at least 2x2, got {d.shape}")
  problem = depth_problem(d)
  if problem:
    raise ValueError(f"{name} {problem}")
  d = d.astype(np.float32, copy=False)
  valid = depth_validity(d)
  return np.where(valid, d, np.float32(0)), valid


def check_rgb(rgb, shape: tuple[int, int], name: str = "rgb") -> np.ndarray:
  """(H, W, 3) float32 image in [0, 1] on the depth's grid `shape`."""
  x = np.asarray(rgb)
  if x.shape != (*tuple(shape), 3):
    raise ValueError(f"{name} must be (H, W, 3) with the depth's (H, W) = {tuple(shape)}, got shape {x.shape}")
  problem = rgb_problem(x)
  if problem:
    raise ValueError(f"{name} {problem}")
  return x.astype(np.float32, copy=False)


def check_image_shape(shape, name: str = "shape") -> tuple[int, int]:
  """(H, W) of an image to render: two integers >= 2."""
  try:
    h, w = (int(s) for s in shape)
  except (TypeError, ValueError):
    raise ValueError(f"{name} must be (H, W), got {shape!r}") from None
  if h < 2 or w < 2:
    raise ValueError(f"{name} must be at least 2x2, got {(h, w)}")
  return h, w


def check_seg(seg, shape: tuple[int, int]) -> np.ndarray:
  """(H, W) int64 labels; None means one label 0 everywhere."""
  if seg is None:
    return np.zeros(shape, dtype=np.int64)
  s = np.asarray(seg)
  if s.shape != tuple(shape):
    raise ValueError(f"seg must have the depth's shape {tuple(shape)}, got {s.shape}")
  if not np.issubdtype(s.dtype, np.integer) or s.dtype == np.bool_:
    raise ValueError(f"seg must hold integer labels, got dtype {s.dtype}")
  return s.astype(np.int64, copy=False)


def check_motions(motions, name: str = "motions") -> dict[int, np.ndarray] | None:
  """{int label: (4, 4) SE(3)} or None (a static scene)."""
  if motions is None:
    return None
  if not isinstance(motions, Mapping):
    raise ValueError(f"{name} must be None or a dict {{label: (4, 4) SE(3)}}, got {type(motions).__name__}")
  out = {}
  for label, transform in motions.items():
    if isinstance(label, (bool, np.bool_)) or not isinstance(label, (int, np.integer)):
      raise ValueError(f"{name} keys must be integer labels, got {label!r}")
    out[int(label)] = check_se3(f"{name}[{int(label)}]", transform)
  return out


def check_positive(name: str, value: float) -> float:
  v = float(value)
  if not np.isfinite(v) or v <= 0:
    raise ValueError(f"{name} must be a positive finite number, got {value}")
  return v


def check_conditioning(cond):
  """Gamma's output: non-finite flow or depth where it is marked valid means the inputs
  overflowed float arithmetic (e.g. K with fx = 1e300): an error, never a valid NaN/inf."""
  if (cond.rgb is None) != (cond.rgb_valid is None):
    raise ValueError("Conditioning.rgb and rgb_valid must both be None or both be arrays")
  if cond.rgb is not None:
    shape = cond.depth_valid.shape
    if cond.rgb.shape != shape + (3,) or cond.rgb.dtype != np.float32:
      raise ValueError(f"Conditioning.rgb must be {shape + (3,)} float32, got {cond.rgb.shape} {cond.rgb.dtype}")
    if cond.rgb_valid.shape != shape or cond.rgb_valid.dtype != np.bool_:
      raise ValueError(
        f"Conditioning.rgb_valid must be {shape} bool, got {cond.rgb_valid.shape} {cond.rgb_valid.dtype}"
      )
    bad_rgb = cond.rgb_valid & ~np.all(np.isfinite(cond.rgb), axis=-1)
    if bad_rgb.any():
      raise ValueError(f"geometrize produced non-finite colours at {int(bad_rgb.sum())} valid rgb pixels")
  bad_flow = cond.flow_valid & ~np.all(np.isfinite(cond.flow), axis=-1)
  bad_depth = cond.depth_valid & ~(np.isfinite(cond.depth) & (cond.depth > 0))
  if bad_flow.any() or bad_depth.any():
    raise ValueError(
      f"geometrize produced non-finite values at {int(bad_flow.sum())} valid flow and {int(bad_depth.sum())} "
      f"valid depth pixels: the inputs (K, depth, poses, motions) are out of floating-point range"
    )
  return cond
