"""Partial-dynamics cases of the synthetic benchmark: `collision` and `deformable` (held-out
clips of the MuJoCo families, data_pipeline/synthetic/families.py).

- collision: only the thrown object's motion (and the static background) is given;
- deformable: only the grasp point's displacement (`points` + `point_displacements`) and
  the static background; the cloth has no SE(3) and the rigid objects' motion is unknown.
Scored on the pixels of the objects whose motion was *not* given (region "undriven": where
they were in the source or are in the target): PSNR, SSIM, LPIPS, depth AbsRel there, and
edit adherence = mean IoU between where the prediction puts each undriven object
(`Prediction.seg`) and where it really went. Baselines: copy_source, and the warps (which
leave undriven objects where they were).

The clip is duck-typed (rgb, depth, seg, K, poses, motions(), meta with "driven",
"deformable", "grasp"); this module never imports data_pipeline.
"""

from __future__ import annotations

import numpy as np

from geometry.camera import project, world_to_camera
from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.clip_item import clip_item
from p3sim_jax.eval.items import EvalItem
from p3sim_jax.eval.partial_scores import undriven_region

# Case name = the clip family; their clips: data_pipeline.synthetic.heldout.HELDOUT_CASES.
PARTIAL_CASES = ("collision", "deformable")


def grasp_prompt(clip, t0: int, t1: int):
  """((1, 2) pixel of the grasp point in frame t0, (1, 3) its displacement t0 -> t1) or (None, None)."""
  grasp = clip.meta.get("grasp")
  if not grasp:
    return None, None
  g = np.asarray(grasp["points"], np.float64)
  xy, z = project(world_to_camera(g[t0], np.asarray(clip.poses[t0], np.float64)), np.asarray(clip.K, np.float64))
  if z <= 1e-6:
    return None, None
  h, w = clip.rgb.shape[1:3]
  if not (0 <= xy[0] <= w - 1 and 0 <= xy[1] <= h - 1):
    return None, None
  return xy[None], (g[t1] - g[t0])[None]


def partial_item_from_clip(clip, case: str, source_frame: int, target_frame: int, clip_name: str) -> EvalItem:
  if case not in PARTIAL_CASES:
    raise BenchmarkError(f"partial case must be one of {PARTIAL_CASES}, got {case!r}")
  t0, t1 = source_frame, target_frame % clip.rgb.shape[0]
  if clip.depth is None or clip.seg is None:
    raise BenchmarkError(f"clip {clip_name!r}: the partial cases need exact depth and labels")
  all_motions = clip.motions(t0, t1) or {0: np.eye(4)}
  driven = [int(d) for d in clip.meta.get("driven", [])] if case == "collision" else []
  motions = {0: np.eye(4)} | {d: all_motions[d] for d in driven if d in all_motions}
  points, displacements = grasp_prompt(clip, t0, t1) if case == "deformable" else (None, None)
  seg0, seg1 = clip.seg[t0].astype(np.int32), clip.seg[t1].astype(np.int32)
  present = {int(v) for v in np.unique(seg0)} | {int(v) for v in np.unique(seg1)}
  undriven = tuple(sorted(present - set(motions)))
  region = undriven_region(seg0, seg1, undriven)
  return clip_item(
    clip,
    case,
    clip_name,
    t0,
    t1,
    seg0=seg0,
    seg1=seg1,
    motions=motions,
    points=points,
    point_displacements=displacements,
    edit_labels=undriven,  # edit adherence: where the undriven objects end up
    regions={"undriven": region},
    meta={
      "given_labels": sorted(motions),
      "undriven_labels": list(undriven),
      "undriven_fraction": float(region.mean()),
    },
  )
