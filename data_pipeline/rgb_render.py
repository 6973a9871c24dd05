"""Target-RGB evidence for training, made the way the simulator makes it at rollout time.

At simulation time Gamma renders the source frame's pixels into the target view through the
source depth's surfaces and z-test (geometry.geometrize(..., rgb=)), and the prompt gives Psi
the RGB codes of that render on the patches Gamma renders reliably (`rgb_sparse`,
p3sim_jax/simulator/prompt.py). The training sequences must show Psi the same evidence,
artefacts included -- never the true target codes. So preprocessing renders, for every pair
(t, t + g) of a clip with g = 1..G, frame t into frame t + g with the clip's own depth,
poses and object motions, encodes the render with the RGB codec, and stores the codes with
one more channel, the patch's validity (token store array rgb_render@g).

Why the store keeps them rather than the loader rendering them: a render is a Gamma call
(meshes, undersurface, an OpenGL pass) plus an RGB-codec encode, tens of milliseconds each;
at a few thousand training sequences per minute a loader would need a GPU codec and many
cores per host, while the store pays it once per pair (data_pipeline/preprocess.py times it;
docs/results.md §2 has the figures).

A clip can give renders when it has depth, poses and intrinsics, and either object poses
(labels without a pose -- a cloth -- have unknown motion and get no RGB, as in the
simulator) or `static=True` (the camera alone moves).
"""

from __future__ import annotations

import numpy as np

from data_pipeline.preprocess import fit_nearest
from geometry import EvidenceRule, GeometrizerConfig, rgb_evidence
from geometry.geometrizer import geometrize_targets
from p3sim_jax.eval.image_io import scale_intrinsics


def can_render(clip, static: bool = False) -> bool:
  if clip.depth is None or clip.poses is None or clip.K is None:
    return False
  return clip.object_poses is not None or static


def fit_intrinsics(K: np.ndarray, shape: tuple[int, int], size: int) -> np.ndarray:
  """K of the centre square crop resized to size x size, as data_pipeline.preprocess.fit_clip
  crops and resizes the frames: the crop moves the principal point, the resize scales it."""
  h, w = shape
  s = min(h, w)
  K = np.array(K, np.float64)
  K[0, 2] -= (w - s) // 2
  K[1, 2] -= (h - s) // 2
  return scale_intrinsics(K, size / s, size / s)


def render_pairs(
  clip,
  rgb: np.ndarray,
  depth: np.ndarray,
  frames: int,
  max_gap: int,
  patch: int,
  config: GeometrizerConfig | None = None,
  static: bool = False,
  rule: EvidenceRule | None = None,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
  """{g: (evidence image (frames - g, S, S, 3) float32, evidence patches (frames - g, S/p, S/p)
  bool)} for g = 1..max_gap: frame t rendered into frame t + g by Gamma, at the store's size S,
  under the simulator's evidence rule (geometry.rgb_evidence).

  rgb, depth: the clip's frames already fitted to S x S (preprocess.fit_clip); the clip's K,
  labels and poses are fitted here the same way. Empty for a clip that cannot give renders.
  """
  if not can_render(clip, static):
    return {}
  cfg = config or GeometrizerConfig()
  rule = rule or EvidenceRule()
  size = rgb.shape[1]
  K = fit_intrinsics(clip.K, clip.size, size)
  seg = fit_nearest(clip.seg, size) if clip.seg is not None else np.zeros((frames, size, size), np.int32)
  out = {g: ([], []) for g in range(1, min(int(max_gap), frames - 1) + 1)}
  for t in range(frames - 1):
    d = np.where(np.isfinite(depth[t]), depth[t], 0.0).astype(np.float32)
    targets = [t + g for g in out if t + g < frames]
    motions = [None if clip.object_poses is None else clip.motions(t, u) for u in targets]
    # Frame t's geometry is built once for all its targets; the flow is not needed here.
    conds = geometrize_targets(
      d, K, clip.poses[t], [(clip.poses[u], m) for u, m in zip(targets, motions)], seg[t], cfg, rgb[t], flow=False
    )
    for u, cond in zip(targets, conds):
      ev = rgb_evidence(cond, patch, rule)
      out[u - t][0].append(ev.image)
      out[u - t][1].append(ev.patches)
  return {g: (np.stack(r), np.stack(v)) for g, (r, v) in out.items() if r}


def render_codes(rendered: np.ndarray, valid: np.ndarray, encode) -> np.ndarray:
  """(n, S, S, 3) renders and (n, G, G) validity -> (n, G, G, n_codes + 1) store codes: the
  RGB codec's codes of the render, then 1 where the patch is valid (0 elsewhere)."""
  # Interpolated colours may exceed [0, 1] by float rounding; the codecs refuse that.
  codes = np.asarray(encode(np.clip(rendered, 0.0, 1.0)), np.int64)
  return np.concatenate([codes, np.asarray(valid, np.int64)[..., None]], axis=-1)
