"""Roll a simulator out over clips, scored against their ground truth (experiments.rollout):
every clip's frames stride, 2*stride, ... predicted from frame 0 with the clip's cameras and
object motions as the requested 3D changes, each prediction fused into the scene memory.

    summary = roll_out_clips(sim, ckpt_step, [(clip, name)], rollout_config, out_dir)

Per trajectory (clip x future) it writes rollout.png, samples_stepN.png (S > 1) and
metrics.json (per-step PSNR and the forward-warp baseline's, evidence counts, timings and the
teacher-forced diagnostics of each step's prompt); config.batch_items trajectories step
together in one batched simulator step (step_rollouts).
"""

from __future__ import annotations

import json
import logging
import os
import time

log = logging.getLogger(__name__)


def _motions(clip, t0: int, t1: int):
  return None if clip.object_poses is None else clip.motions(t0, t1)


def teacher_forced(sim, forcer, out, clip, t0: int, t1: int) -> dict:
  """The step's diagnostics table (p3sim_jax.eval.diagnostics): Psi's teacher-forced NLL and
  accuracy of the true frame t1's codes under the prompt the step actually used, beside the
  copy prior (from that prompt's source codes and flow), chance and the codec, split by
  covisibility of the true frames t0 -> t1."""
  from p3sim_jax.eval.diagnostics import StepInput, diagnose_steps, step_table
  from p3sim_jax.eval.synthetic import covisibility

  seg = (None, None) if clip.seg is None else (clip.seg[t0], clip.seg[t1])
  cov = covisibility(
    clip.K, clip.poses[t0], clip.depth[t0], seg[0], clip.poses[t1], clip.depth[t1], seg[1], _motions(clip, t0, t1)
  )
  step = StepInput.from_prepared(out, clip.rgb[t1], clip.depth[t1], cov, name=f"frame {t0} -> {t1}")
  [d] = diagnose_steps(forcer, sim.vocab, sim.codecs, [step])
  return step_table(sim.vocab, d)


def _series(records: list[dict], modality: str, column: str) -> list:
  """One column of every step's teacher-forced table (split "all"); None where a step has no such tokens."""
  return [r["teacher_forced"].get(modality, {}).get("all", {}).get(column) for r in records]


class _Trajectory:
  """One rollout of one clip (one future): its run, targets, figures' rows and records."""

  def __init__(self, sim, clip, clip_name: str, config, future: int, out_dir: str):
    import jax

    from p3sim_jax.simulator import check_frame

    if clip.depth is None:
      raise ValueError(f"clip {clip_name} has no depth; the simulator needs frame 0's depth")
    stride, steps = int(config.rollout.stride), int(config.rollout.steps)
    self.targets = [stride * (i + 1) for i in range(steps) if stride * (i + 1) < clip.rgb.shape[0]]
    if not self.targets:
      raise ValueError(f"clip {clip_name} has {clip.rgb.shape[0]} frames: nothing to predict with stride {stride}")
    self.clip, self.clip_name, self.future, self.out_dir = clip, clip_name, future, out_dir
    self.seg0 = None if clip.seg is None else clip.seg[0]
    first = check_frame(
      clip.rgb[0],
      clip.depth[0],
      clip.K,
      clip.poses[0],
      self.seg0,
      size=sim.image_size,
      name=f"clip {clip_name} frame 0",
    )
    self.run = sim.start(first)
    # future 0 keeps the single rollout's keys; future f draws from seed + f
    self.base = jax.random.key(int(config.rollout.seed) + future)
    self.rows, self.records, self.prev = [], [], 0
    self.t_start = time.time()

  @property
  def done(self) -> bool:
    return len(self.records) == len(self.targets)

  def next_step(self):
    """(target pose, motions, key) of the next step."""
    import jax

    i = len(self.records)
    t = self.targets[i]
    return self.clip.poses[t], _motions(self.clip, self.prev, t), jax.random.fold_in(self.base, i)


def _record_step(sim, forcer, traj: _Trajectory, out, seconds: float) -> dict:
  """Score step i of a trajectory (PSNR, the warp baseline, the teacher-forced table) and keep its figure row."""
  import numpy as np

  from geometry.forward_warp import forward_warp
  from p3sim_jax.eval.image_metrics import psnr
  from p3sim_jax.simulator.figures import sample_strip

  clip, i, prev = traj.clip, len(traj.records), traj.prev
  t = traj.targets[i]
  source = traj.run.frames[-2]  # the step's source (the run has integrated its prediction since)
  gt = clip.rgb[t]
  # Baseline: forward-warping the observed frame 0 straight to frame t.
  warp = forward_warp(
    clip.rgb[0][None],
    clip.depth[0][None],
    clip.K,
    clip.poses[0][None],
    clip.poses[t],
    seg=traj.seg0,
    motions=_motions(clip, 0, t),
    fill="background",
  )
  tf = teacher_forced(sim, forcer, out, clip, prev, t)
  ceiling = np.asarray(sim.codecs["rgb"].decode(sim.codecs["rgb"].encode(gt[None])))[0]
  rec = dict(
    step=i + 1,
    frame=t,
    psnr=float(psnr(out.rgb[0], gt)),
    psnr_samples=[float(psnr(x, gt)) for x in out.rgb],
    psnr_rgb_codec_ceiling=float(psnr(ceiling, gt)),  # the ground truth through the codec
    teacher_forced=tf,  # {modality: {split: row}}, see p3sim_jax/eval/diagnostics.py
    psnr_warp_bgfill_from_frame0=float(psnr(warp.rgb, gt)),
    depth_abs_rel=(
      float(np.median(np.abs(out.depth[0] - clip.depth[t])[clip.depth[t] > 0] / clip.depth[t][clip.depth[t] > 0]))
      if clip.depth is not None
      else None
    ),
    evidence=dict(out.prompt.counts),
    layout=vars(out.prompt.layout).copy(),
    memory_frames=traj.run.memory.frames,
    seconds=seconds,
    timings={k: round(v, 3) for k, v in out.timings.items()},
  )
  traj.records.append(rec)
  log.info(
    "%s step %d/%d (frame %d): PSNR %.2f dB (warp from frame 0: %.2f dB, codec ceiling %.2f dB), "
    "teacher-forced RGB NLL/value of the truth %.3f (copy prior %.3f, chance %.3f), acc %.3f (copy %.3f), "
    "%d/%d depth and %d/%d RGB patches from Gamma, %.1f s",
    traj.clip_name if not traj.future else f"{traj.clip_name} future {traj.future}",
    i + 1,
    len(traj.targets),
    t,
    rec["psnr"],
    rec["psnr_warp_bgfill_from_frame0"],
    rec["psnr_rgb_codec_ceiling"],
    *(tf.get("rgb", {}).get("all", {}).get(k, float("nan")) for k in ("model_nll", "copy_nll", "chance_nll")),
    *(tf.get("rgb", {}).get("all", {}).get(k, float("nan")) for k in ("model_acc", "copy_acc")),
    out.prompt.counts["depth_sparse"],
    sim.vocab.num_patches,
    out.prompt.counts["rgb_sparse"],
    sim.vocab.num_patches,
    rec["seconds"],
  )
  c = out.conditioning
  traj.rows.append(
    dict(
      source=source.rgb,
      sparse_depth=c.depth,
      sparse_valid=c.depth_valid,
      flow=c.flow,
      flow_valid=c.flow_valid,
      rendered_rgb=c.rgb,
      prediction=out.rgb[0],
      pred_depth=out.depth[0],
      target=gt,
      label=f"step {i + 1}: frame {prev} -> {t}   PSNR {rec['psnr']:.2f} dB",
    )
  )
  if len(out.rgb) > 1:  # the distribution over futures of this step
    sample_strip(out.rgb, gt, os.path.join(traj.out_dir, f"samples_step{i + 1}.png"), rec["psnr_samples"])
  traj.prev = t
  return rec


def _finish(config, sim, ckpt_step, traj: _Trajectory) -> dict:
  """Write a finished trajectory's rollout.png and metrics.json; its summary."""
  import numpy as np

  from p3sim_jax.simulator.figures import rollout_strip

  records = traj.records
  png = rollout_strip(traj.rows, os.path.join(traj.out_dir, "rollout.png"))
  summary = dict(
    clip=traj.clip_name,
    workdir=os.path.abspath(config.workdir),
    checkpoint_step=ckpt_step,
    codecs={m: getattr(c, "identity", repr(c)) for m, c in sim.codecs.items()},
    steps=len(records),
    psnr=[r["psnr"] for r in records],
    psnr_median=float(np.median([r["psnr"] for r in records])),
    psnr_warp_bgfill_from_frame0=[r["psnr_warp_bgfill_from_frame0"] for r in records],
    psnr_rgb_codec_ceiling=[r["psnr_rgb_codec_ceiling"] for r in records],
    # teacher-forced NLL (nats per value) and top-1 accuracy of the true frame's codes, beside the copy prior's
    tf_rgb_nll=_series(records, "rgb", "model_nll"),
    tf_rgb_acc=_series(records, "rgb", "model_acc"),
    copy_rgb_nll=_series(records, "rgb", "copy_nll"),
    copy_rgb_acc=_series(records, "rgb", "copy_acc"),
    tf_depth_nll=_series(records, "depth", "model_nll"),
    copy_depth_nll=_series(records, "depth", "copy_nll"),
    png=png,
    seconds=time.time() - traj.t_start,
  )
  if traj.future:
    summary["future"] = traj.future
  with open(os.path.join(traj.out_dir, "metrics.json"), "w") as f:
    json.dump(dict(summary=summary, steps=records), f, indent=1, default=str)
  return summary


def roll_out_clips(sim, ckpt_step, clips, config, out_dir: str, *, t_start: float | None = None) -> dict:
  """Roll out each (clip, name) x config.rollout.futures independent futures, config.batch_items
  trajectories per batched simulator step (in lockstep). One trajectory writes into out_dir and
  returns its summary; several write into out_dir/<clip>[_future<f>] (each when it is done) and
  return {"trajectories": [summaries], ...}. t_start: when the run began (its summary's seconds)."""
  import numpy as np

  from p3sim_jax.simulator.rollout import step_rollouts
  from p3sim_jax.simulator.teacher_forcing import TeacherForcer

  t_start = time.time() if t_start is None else t_start
  futures, batch = int(config.rollout.get("futures", 1)), int(config.get("batch_items", 1))
  if futures < 1 or batch < 1:
    raise ValueError(f"rollout.futures and batch_items must be >= 1, got {futures} and {batch}")
  single = len(clips) == 1 and futures == 1
  os.makedirs(out_dir, exist_ok=True)
  trajectories = []
  for clip, name in clips:
    for f in range(futures):
      sub = out_dir if single else os.path.join(out_dir, name if futures == 1 else f"{name}_future{f}")
      os.makedirs(sub, exist_ok=True)
      trajectories.append(_Trajectory(sim, clip, name, config, f, sub))
  forcer = TeacherForcer.from_sampler(sim.sampler)  # one extra forward pass per step
  samples = int(config.rollout.samples)
  summaries = []
  for g in range(0, len(trajectories), batch):
    group = trajectories[g : g + batch]
    while True:
      live = [tr for tr in group if not tr.done]
      if not live:
        break
      t0 = time.time()
      poses, motions, keys = zip(*(tr.next_step() for tr in live))
      outs = step_rollouts([tr.run for tr in live], poses, motions, keys, num_samples=samples, pad_to=len(group))
      seconds = (time.time() - t0) / len(live)  # the batch's wall time, shared
      for tr, out in zip(live, outs):
        _record_step(sim, forcer, tr, out, seconds)
    summaries += [_finish(config, sim, ckpt_step, tr) for tr in group]
  if single:
    return summaries[0]
  return dict(
    trajectories=summaries,
    clips=[n for _, n in clips],
    futures=futures,
    batch_items=batch,
    psnr_median=float(np.median([x for s in summaries for x in s["psnr"]])),
    seconds=time.time() - t_start,
  )
