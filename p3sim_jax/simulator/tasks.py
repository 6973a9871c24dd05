"""The tasks of experiments.simulate, one function each: (context, scene) -> JSON-able record.

A scene is a synthetic clip of the task's family (ground truth known) or a user's frame
(`UserScene`: no truth, motions and prompts from the config). Known-dynamics tasks (nvs,
rigid, joint, scene, object) run the simulator's Rollout; partial-dynamics tasks
(collision, agents, deformable) run PartialDynamics; amodal removes an object.
Each writes strip.png (input, conditioning, predictions, truth), rollout.gif and, where
the memory is extracted, meshes/.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np

from p3sim_jax.eval.partial_scores import masked_psnr, undriven_scores
from p3sim_jax.simulator import check_frame
from p3sim_jax.simulator.amodal import amodal_step, object_centre, orbit_poses
from p3sim_jax.simulator.task_figures import depth_tile, flow_tile, labels_tile, outline, panel_grid, write_animation
from p3sim_jax.simulator.types import PointPrompt


@dataclasses.dataclass
class Context:
  sim: object  # Simulator
  pd: object  # PartialDynamics
  out: str
  seed: int
  samples: int
  steps: int
  mesh_format: str


@dataclasses.dataclass
class UserScene:
  """A user's frame: no ground truth. known: {label: SE(3)} given; points: PointPrompt | None."""

  frame: object  # Frame
  known: dict
  points: object
  label: int  # object of interest (amodal, object, rigid); -1: the largest
  camera_move: np.ndarray  # (4, 4) source -> target camera (world-from-camera composed on the right)
  deformable: tuple = ()


def _psnr(a, b, mask=None):
  """PSNR over `mask` (None: every pixel), in float64; NaN for an empty mask."""
  m = np.ones(np.shape(a)[:2], bool) if mask is None else mask
  return masked_psnr(np.asarray(a, np.float64), np.asarray(b, np.float64), m)


def first_frame(ctx, scene):
  if isinstance(scene, UserScene):
    return scene.frame
  c = scene
  return check_frame(c.rgb[0], c.depth[0], c.K, c.poses[0], c.seg[0], size=ctx.sim.image_size)


def largest_object(frame, label: int = -1) -> int:
  """`label` if given (> 0), else the largest object clear of the image border (else the largest)."""
  if label is not None and label > 0:
    return int(label)
  if frame.seg is None:
    raise ValueError("this task needs labels (seg) to pick an object")
  counts = np.bincount(frame.seg.ravel())
  counts[0] = 0
  if counts.max() == 0:
    raise ValueError("no object in the frame")
  border = np.unique(np.concatenate([frame.seg[0], frame.seg[-1], frame.seg[:, 0], frame.seg[:, -1]]))
  inside = counts.copy()
  inside[border[border < len(inside)]] = 0
  return int(inside.argmax() if inside.max() > 0 else counts.argmax())


def _truth(scene, t):
  return None if isinstance(scene, UserScene) else (scene.rgb[t], scene.depth[t], scene.seg[t])


def _targets(scene, steps):
  """[(target pose, motions prev->target)] of a known-dynamics rollout."""
  if isinstance(scene, UserScene):
    pose, out = scene.frame.pose, []
    for _ in range(steps):
      pose = pose @ scene.camera_move
      out.append((pose, scene.known or None))
    return out
  n = min(steps, scene.num_frames - 1)
  return [(scene.poses[t], scene.motions(t - 1, t)) for t in range(1, n + 1)]


def _rollout(ctx, first, targets, scene, title):
  run = ctx.sim.start(first)
  base = jax.random.key(ctx.seed)
  rows, records, gif = [], [], [first.rgb]
  for i, (pose, motions) in enumerate(targets):
    out = run.step(pose, motions, key=jax.random.fold_in(base, i), num_samples=ctx.samples)
    truth = _truth(scene, i + 1) if scene is not None else None
    c = out.conditioning
    tiles = [
      ("input", run.frames[-2].rgb),
      ("sparse depth", depth_tile(c.depth, c.depth_valid)),
      ("flow given", flow_tile(c.flow, c.flow_valid)),
      ("pred depth", depth_tile(out.depth[0])),
    ] + [(f"pred rgb {s}", out.rgb[s]) for s in range(len(out.rgb))]
    rec = {
      "step": i + 1,
      "evidence": dict(out.prompt.counts),
      "timings": {k: round(v, 3) for k, v in out.timings.items()},
    }
    if truth is not None:
      tiles.append(("truth", truth[0]))
      rec["psnr"] = [_psnr(x, truth[0]) for x in out.rgb]
    rows.append((f"{title} step {i + 1}", tiles))
    records.append(rec)
    gif.append(out.rgb[0])
  return run, rows, records, gif


def _write(ctx, rows, gif):
  files = {"strip": panel_grid(rows, os.path.join(ctx.out, "strip.png"))}
  if gif:
    files["animation"] = write_animation(gif, os.path.join(ctx.out, "rollout.gif"))
  return files


def known_dynamics(ctx, scene, title: str) -> dict:
  """nvs / rigid / joint: the clip's cameras and object motions (or the user's) as the 3D change."""
  first = first_frame(ctx, scene)
  _, rows, records, gif = _rollout(ctx, first, _targets(scene, ctx.steps), scene, title)
  return {"steps": records, "files": _write(ctx, rows, gif)}


def _extract(ctx, run, labels=None):
  from geometry.extraction import export_extraction

  frames = [(f.rgb, f.depth, f.K, f.pose) for f in run.frames]
  paths = export_extraction(run.memory, os.path.join(ctx.out, "meshes"), frames, fmt=ctx.mesh_format, labels=labels)
  return {k: str(v) for k, v in paths.items()}, frames


def scene_task(ctx, scene) -> dict:
  """Roll the camera path out, then extract the fused scene map and every object from mu."""
  from geometry.extraction import object_mesh, orbit_pose, render_mesh, scene_map, turntable

  first = first_frame(ctx, scene)
  run, rows, records, gif = _rollout(ctx, first, _targets(scene, ctx.steps), scene, "scene")
  meshes, frames = _extract(ctx, run)
  smap = scene_map(run.memory, frames)
  centre = smap.vertices.mean(axis=0)
  above = orbit_pose(centre, float(np.linalg.norm(first.pose[:3, 3] - centre)) * 1.3, 0.6, np.deg2rad(55.0))
  pics = [
    ("first camera", render_mesh(smap, first.K, first.pose, first.size)),
    ("from above", render_mesh(smap, first.K, above, first.size)),
  ]
  objects = [lab for lab in run.memory.labels if lab]
  rows.append(("scene map", pics))
  for lab in objects[:4]:
    tt = turntable(object_mesh(run.memory, lab, frames), size=first.size[0], views=3)
    w = first.size[1]
    rows.append((f"object {lab}", [(f"view {k}", tt[:, k * w : (k + 1) * w]) for k in range(3)]))
  return {
    "steps": records,
    "meshes": meshes,
    "scene_map_vertices": int(len(smap.vertices)),
    "files": _write(ctx, rows, gif),
  }


def object_task(ctx, scene) -> dict:
  """Object-centric novel views: orbit the object of interest, then extract its completed mesh."""
  from geometry.extraction import object_mesh, turntable

  first = first_frame(ctx, scene)
  label = largest_object(first, getattr(scene, "label", -1))
  centre = object_centre(first, label)
  angles = np.linspace(0, 40.0, ctx.steps + 1)[1:] * (1 if ctx.seed % 2 == 0 else -1)
  targets = [(p, None) for p in orbit_poses(first.pose, centre, angles)]
  run, rows, records, gif = _rollout(ctx, first, targets, None, f"orbit object {label}")
  meshes, frames = _extract(ctx, run, labels=[label])
  mesh = object_mesh(run.memory, label, frames)
  tt = turntable(mesh, size=first.size[0], views=4)
  w = first.size[1]
  rows.append((f"object {label} completed", [(f"view {k}", tt[:, k * w : (k + 1) * w]) for k in range(4)]))
  return {
    "label": label,
    "orbit_degrees": angles.tolist(),
    "steps": records,
    "meshes": meshes,
    "files": _write(ctx, rows, gif),
  }


def _partial_inputs(scene, t0, t1, task):
  """(known motions, points, deformable labels, undriven labels) of one clip step."""
  if isinstance(scene, UserScene):
    return scene.known, scene.points, scene.deformable, None
  motions = scene.motions(t0, t1)
  driven = [int(d) for d in scene.meta.get("driven", [])]
  deformable = tuple(int(d) for d in scene.meta.get("deformable", []))
  known = {0: np.eye(4)} | {d: motions[d] for d in driven if d in motions}
  points = None
  if task == "deformable" and "grasp" in scene.meta:
    g = np.asarray(scene.meta["grasp"]["points"])
    cam = (g[t0] - scene.poses[t0][:3, 3]) @ scene.poses[t0][:3, :3]
    uv = cam @ scene.K.T
    xy = uv[:2] / uv[2]
    h, w = scene.size
    if cam[2] > 0 and 0 <= xy[0] <= w - 1 and 0 <= xy[1] <= h - 1:
      points = PointPrompt(xy[None], (g[t1] - g[t0])[None])
  labels = {int(v) for v in np.unique(scene.seg[t0])} | {int(v) for v in np.unique(scene.seg[t1])}
  undriven = sorted(labels - set(known) - {0})
  return known, points, deformable, undriven


def partial_task(ctx, scene, task: str) -> dict:
  """collision / agents / deformable: motion given for the driven part only; S futures."""
  first = first_frame(ctx, scene)
  known, points, deformable, undriven = _partial_inputs(scene, 0, 1, task)
  target = scene.frame.pose @ scene.camera_move if isinstance(scene, UserScene) else scene.poses[1]
  out = ctx.pd.step(first, target, known, points, deformable=deformable, key=ctx.seed, num_samples=ctx.samples)
  truth = _truth(scene, 1)
  given = np.isin(first.seg, list(known)) & out.flow_known if first.seg is not None else out.flow_known
  head = [
    ("input + given", outline(first.rgb, given)),
    ("flow given", flow_tile(out.conditioning.flow if points is None else out.flow[0], out.flow_known)),
    ("depth given", depth_tile(out.conditioning.depth, out.conditioning.depth_valid)),
  ]
  if truth is not None:
    head += [("truth rgb", truth[0]), ("truth labels", labels_tile(truth[2]))]
    if scene.flow is not None:
      head.append(("truth flow", flow_tile(scene.flow[0], scene.flow_valid[0])))
  rows = [(f"{task}: input and given motion", head)]
  for s in range(len(out.rgb)):
    rows.append(
      (
        f"sample {s}",
        [
          ("pred flow", flow_tile(out.flow[s])),
          ("pred depth", depth_tile(out.depth[s])),
          ("pred rgb", out.rgb[s]),
          ("pred labels", labels_tile(out.seg[s]) if out.seg is not None else None),
        ],
      )
    )
  rec = {
    "known_labels": sorted(known),
    "points": None if points is None else np.round(np.hstack([points.pixels, points.displacements]), 5).tolist(),
    "evidence": dict(out.prompt.counts),
    "timings": {k: round(v, 3) for k, v in out.timings.items()},
  }
  if truth is not None and out.seg is not None:
    rec["scores"] = undriven_scores(out.rgb, out.depth, out.seg, truth[0], truth[1], truth[2], first.seg, undriven)
  # Multi-step: chained steps from each prediction (sample 0), motion given as in step 1.
  n = ctx.steps if isinstance(scene, UserScene) else min(ctx.steps, scene.num_frames - 1)
  poses, knowns, pts = [], [], []
  for t in range(1, n + 1):
    k, p, _, _ = _partial_inputs(scene, t - 1, t, task)
    poses.append(target if isinstance(scene, UserScene) else scene.poses[t])
    knowns.append(k)
    pts.append(p if t == 1 else None)  # later steps: the grasp point's pixel is in a predicted frame
  gif = [first.rgb]
  try:
    chain = ctx.pd.rollout(first, poses, knowns, pts, deformable=deformable, key=ctx.seed)
    gif += [o.rgb[0] for o in chain]
    rec["rollout_steps"] = len(chain)
  except ValueError as e:  # a later step's known label vanished from the predicted labels
    rec["rollout_stopped"] = str(e)
  rec["files"] = _write(ctx, rows, gif)
  return rec


def amodal_task(ctx, scene, renderer_without=None) -> dict:
  """Remove the object of interest and predict what lies behind it; then orbit it."""
  first = first_frame(ctx, scene)
  label = largest_object(first, getattr(scene, "label", -1))
  res = amodal_step(ctx.pd, first, label, key=ctx.seed, num_samples=ctx.samples)
  patch = ctx.sim.vocab.patch_size
  shown = np.repeat(np.repeat(~res.hidden_patches, patch, 0), patch, 1)
  head = [
    ("input", outline(first.rgb, res.removed)),
    ("context shown", first.rgb * shown[..., None]),
    ("depth given", depth_tile(res.step.conditioning.depth, res.step.conditioning.depth_valid)),
  ]
  behind = renderer_without(label) if renderer_without is not None else None
  if behind is not None:
    head.append(("truth behind", behind[0]))
  rows = [(f"amodal: remove object {label}", head)]
  rows.append(
    (
      "predictions",
      [(f"pred rgb {s}", res.rgb[s]) for s in range(len(res.rgb))] + [("pred depth", depth_tile(res.depth[0]))],
    )
  )
  rec = {"label": label, "removed_pixels": int(res.removed.sum()), "evidence": dict(res.step.prompt.counts)}
  if behind is not None:
    rec["psnr_behind"] = [_psnr(x, behind[0], res.removed) for x in res.rgb]
    m = res.removed & (behind[1] > 0)
    rec["depth_abs_rel_behind"] = [float(np.mean(np.abs(d[m] - behind[1][m]) / behind[1][m])) for d in res.depth]
  # The object seen from around it (object-centric novel views, known dynamics).
  centre = object_centre(first, label)
  rec["orbit"] = []
  for deg, pose in zip((-25.0, 25.0), orbit_poses(first.pose, centre, [-25.0, 25.0])):  # each from the input
    _, orbit_rows, orbit_records, _ = _rollout(ctx, first, [(pose, None)], None, f"around it, {deg:+.0f} deg:")
    rows += orbit_rows
    rec["orbit"] += [dict(r, degrees=deg) for r in orbit_records]
  rec["files"] = _write(ctx, rows, [first.rgb] + [res.rgb[0]])
  return rec


def task_record(ctx, task: str, scene, renderer_without=None) -> dict:
  """The record of one task (experiments.simulate's TASKS) on its scene."""
  if task in ("nvs", "rigid", "joint"):
    return known_dynamics(ctx, scene, task)
  if task == "scene":
    return scene_task(ctx, scene)
  if task == "object":
    return object_task(ctx, scene)
  if task == "amodal":
    return amodal_task(ctx, scene, renderer_without)
  return partial_task(ctx, scene, task)
