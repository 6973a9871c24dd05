"""The project's synthetic benchmark: held-out clips of the synthetic world turned into
novel-view (camera moves, objects static), object-motion (camera static, objects move) and
joint cases, scored separately on covisible and disoccluded target pixels.

Layout: `ROOT/<case>/<clip>/` clip directories (data_pipeline's clip format). Each clip gives
one item per target frame in `target_frames` (source = frame 0). This module never imports
data_pipeline (p3sim_jax must not): the caller passes `load_clip` (and generates clips with
data_pipeline.synthetic.heldout), see experiments/evaluate.py.

Covisibility is exact: every target pixel is lifted with the target's true depth, moved back
to the source time by the inverse motion of the object it belongs to, projected into the
source camera and depth-tested (and label-tested) against the source's true depth. A target
pixel that passes is covisible; every other pixel is disoccluded (newly revealed, out of the
source frustum, or occluded there) -- where a world model must beat warping.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.clip_item import clip_item
from p3sim_jax.eval.items import EvalItem

CASES = ("nvs", "object", "joint")  # their clips: data_pipeline.synthetic.heldout.HELDOUT_CASES


def _is_identity(m: np.ndarray, atol: float = 1e-6) -> bool:
  return bool(np.abs(np.asarray(m) - np.eye(4)).max() <= atol)


def covisibility(
  K: np.ndarray,
  source_pose: np.ndarray,
  source_depth: np.ndarray,
  source_seg: np.ndarray | None,
  target_pose: np.ndarray,
  target_depth: np.ndarray,
  target_seg: np.ndarray | None,
  motions: dict[int, np.ndarray] | None,
  rel_tol: float = 0.03,
) -> np.ndarray:
  """(H, W) bool: target pixels whose surface point is visible in the source view."""
  H, W = target_depth.shape
  ii, jj = np.mgrid[0:H, 0:W]
  pix = np.stack([jj, ii, np.ones_like(ii)], -1).reshape(-1, 3).astype(np.float64)
  d = target_depth.reshape(-1).astype(np.float64)
  valid = np.isfinite(d) & (d > 0)
  Xw = ((pix @ np.linalg.inv(K).T) * np.where(valid, d, 0)[:, None]) @ target_pose[:3, :3].T + target_pose[:3, 3]
  lab_t = np.zeros(H * W, np.int64) if target_seg is None else target_seg.reshape(-1).astype(np.int64)
  if motions is not None:
    for label in np.unique(lab_t):
      m = motions.get(int(label))
      if m is None:  # unknown motion: cannot be matched, stays "not covisible"
        valid &= lab_t != label
        continue
      if not _is_identity(m):
        sel = lab_t == label
        inv = np.linalg.inv(m)
        Xw[sel] = Xw[sel] @ inv[:3, :3].T + inv[:3, 3]
  T_cs = np.linalg.inv(source_pose)
  Xs = Xw @ T_cs[:3, :3].T + T_cs[:3, 3]
  z = Xs[:, 2]
  valid &= z > 1e-6
  uv = (Xs @ K.T)[:, :2] / np.where(valid, z, 1.0)[:, None]
  u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
  valid &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
  u, v = np.where(valid, u, 0), np.where(valid, v, 0)
  ds = source_depth[v, u].astype(np.float64)
  valid &= np.isfinite(ds) & (ds > 0) & (np.abs(ds - z) <= rel_tol * z)
  if source_seg is not None and target_seg is not None:
    valid &= source_seg[v, u] == lab_t
  return valid.reshape(H, W)


def item_from_clip(clip, case: str, source_frame: int, target_frame: int, clip_name: str) -> EvalItem:
  """One synthetic case from a clip (duck-typed: rgb, depth, seg, K, poses, motions())."""
  t0, t1 = source_frame, target_frame % clip.rgb.shape[0]
  if clip.depth is None:
    raise BenchmarkError(f"clip {clip_name!r}: the synthetic benchmark needs exact depth")
  motions = clip.motions(t0, t1) if clip.object_poses is not None else None
  seg0 = None if clip.seg is None else clip.seg[t0].astype(np.int32)
  seg1 = None if clip.seg is None else clip.seg[t1].astype(np.int32)
  K = np.asarray(clip.K, np.float64)
  cov = covisibility(K, clip.poses[t0], clip.depth[t0], seg0, clip.poses[t1], clip.depth[t1], seg1, motions)
  edited = tuple(
    sorted(
      int(l)
      for l, m in (motions or {}).items()
      if l != 0 and not _is_identity(m) and seg0 is not None and np.any(seg0 == l)
    )
  )
  return clip_item(
    clip,
    case,
    clip_name,
    t0,
    t1,
    seg0=seg0,
    seg1=seg1,
    motions=motions,
    edit_labels=edited,
    regions={"covisible": cov, "disoccluded": ~cov},
    meta={"covisible_fraction": float(cov.mean())},
  )


class SyntheticBenchmark:
  name = "synthetic"

  def __init__(self, root: str, load_clip: Callable[[str], object], target_frames: tuple[int, ...] = (-1,)):
    if not os.path.isdir(root):
      raise BenchmarkError(f"synthetic benchmark root {root!r} is not a directory")
    self.root, self._load_clip, self.target_frames = root, load_clip, tuple(target_frames)
    self._index: dict[str, tuple[str, str, int]] = {}
    self.listing_errors: dict[str, str] = {}
    from p3sim_jax.eval.partial_cases import PARTIAL_CASES

    for case in CASES + PARTIAL_CASES:
      d = os.path.join(root, case)
      if not os.path.isdir(d):
        continue
      for clip_name in sorted(os.listdir(d)):
        cdir = os.path.join(d, clip_name)
        if clip_name.startswith(".") or not os.path.isdir(cdir):
          continue
        frames = self._num_frames(cdir)
        if frames is None:
          self.listing_errors[f"{case}/{clip_name}"] = f"clip {case}/{clip_name}: unreadable meta.json"
          continue
        for t in self.target_frames:
          t1 = t % frames
          self._index[f"{case}/{clip_name}/t0-{t1}"] = (case, clip_name, t1)
    if not self._index and not self.listing_errors:
      raise BenchmarkError(f"no clips under {root!r}/{{{','.join(CASES + PARTIAL_CASES)}}}/")

  @staticmethod
  def _num_frames(cdir: str) -> int | None:
    import json

    try:
      with open(os.path.join(cdir, "meta.json")) as f:
        return int(json.load(f)["frames"])
    except Exception:
      return None

  def item_names(self) -> list[str]:
    return sorted(self._index)

  def prediction_file(self, name: str) -> str:
    case, clip_name, t1 = self._index[name]
    return f"{case}/{clip_name}/{t1:03d}.png"

  def clip(self, name: str):
    """(clip, source frame, target frame) behind item `name`: its ground truth beyond the
    item's inputs (every object's motion, for diagnostics)."""
    case, clip_name, t1 = self._index[name]
    clip = self._load_clip(os.path.join(self.root, case, clip_name))
    return clip, 0, t1 % clip.rgb.shape[0]

  def load(self, name: str) -> EvalItem:
    case, clip_name, t1 = self._index[name]
    clip = self._load_clip(os.path.join(self.root, case, clip_name))
    if case in CASES:
      return item_from_clip(clip, case, 0, t1, clip_name)
    from p3sim_jax.eval.partial_cases import partial_item_from_clip

    return partial_item_from_clip(clip, case, 0, t1, clip_name)
