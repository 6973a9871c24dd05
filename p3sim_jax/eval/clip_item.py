"""An EvalItem from frames t0 -> t1 of a clip with exact ground truth: what the synthetic
benchmark's cases (synthetic.py, partial_cases.py) share; each decides the motions given,
the regions scored and its own meta."""

from __future__ import annotations

import numpy as np

from p3sim_jax.eval.items import EvalItem, PredictorInput, validate_item


def clip_item(
  clip,
  case: str,
  clip_name: str,
  t0: int,
  t1: int,
  *,
  seg0: np.ndarray | None,
  seg1: np.ndarray | None,
  motions: dict[int, np.ndarray] | None,
  edit_labels: tuple[int, ...],
  regions: dict[str, np.ndarray],
  meta: dict,
  points: np.ndarray | None = None,
  point_displacements: np.ndarray | None = None,
) -> EvalItem:
  """Item `case/clip_name/t{t0}-{t1}` of a duck-typed clip (rgb, depth, K, poses); meta joins
  the common {case, group, clip, source_frame, target_frame}."""
  inputs = PredictorInput(
    name=f"{case}/{clip_name}/t{t0}-{t1}",
    source_rgb=clip.rgb[t0][None].astype(np.float32),
    source_poses=clip.poses[t0][None],
    K=np.asarray(clip.K, np.float64),
    target_pose=clip.poses[t1],
    source_depth=clip.depth[t0][None].astype(np.float32),
    source_seg=seg0,
    motions=motions,
    points=points,
    point_displacements=point_displacements,
  )
  return validate_item(
    EvalItem(
      inputs=inputs,
      target_rgb=clip.rgb[t1].astype(np.float32),
      prediction_file=f"{case}/{clip_name}/{t1:03d}.png",
      target_seg=seg1,
      edit_labels=edit_labels,
      regions=regions,
      target_depth=clip.depth[t1].astype(np.float32),
      meta={"case": case, "group": case, "clip": clip_name, "source_frame": t0, "target_frame": t1, **meta},
    )
  )
