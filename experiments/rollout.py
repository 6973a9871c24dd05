"""Multi-step rollout of the P3Sim simulator on a synthetic clip (or any clip directory).

    python -m experiments.rollout --config experiments/configs/rollout.py --workdir runs/tiny \
        [--config.clip.case=object] [--config.codecs.rgb=runs/hlq_rgb/codec] [--out DIR]

Loads Psi from the pretraining workdir (latest checkpoint) and the codecs, then predicts
clip frames stride, 2*stride, ... from frame 0, with the clip's ground-truth cameras and
object motions as the requested 3D changes; every prediction is fused into the scene
memory, so each step's conditioning comes from all frames so far. Writes to --out:
  rollout.png    one row per step: source | Gamma's sparse depth | flow | prediction |
                 predicted depth | ground truth
  samples_stepN.png  with --config.rollout.samples=S > 1: the S samples of step N and the truth
  metrics.json   per-step PSNR (and the forward-warp baseline's), evidence patch counts, timings,
                 and the teacher-forced diagnostics of each step's prompt (`teacher_forced`: NLL and
                 accuracy of the true frame's codes, the copy prior, chance, the codec; by split)
The last stdout line is metrics.json's summary as one JSON object.

Several trajectories: --config.clip.count=N held-out clips and/or --config.rollout.futures=F
independent futures of each; --config.batch_items=B of them step together in one batched
simulator step (Simulator.step_many). Each then writes the files above into
--out/<clip>[_future<f>] when it is done, and the last line lists their summaries.

This module also registers the evaluation predictor "p3sim" (p3sim_jax.eval.predictors):
    python -m experiments.evaluate --benchmark synthetic --data runs/eval/synthetic_data \
        --predictor experiments.rollout:p3sim_predictor --out runs/eval/synthetic_p3sim
reads the rollout config from $P3SIM_CONFIG (default: configs/rollout.py) and the pretraining
workdir from $P3SIM_WORKDIR (default: the config's workdir).
"""

from __future__ import annotations

import json
import logging
import os
import time

from absl import flags

from experiments import cli
from experiments.logging_filters import QuietLibraries

CONFIG = None  # flags are defined only when run as a program: importing this module (the
# evaluation runner does, for the predictor) must not clash with its --config


def _define_flags():
  global CONFIG
  CONFIG = cli.define_config("rollout")
  flags.DEFINE_string("workdir", None, "Pretraining workdir (overrides config.workdir).")
  flags.DEFINE_string("out", None, "Output folder (overrides config.out).")


log = logging.getLogger("rollout")


def build_simulator(config):
  """Simulator from a rollout config: Psi from config.workdir, codecs from config.codecs."""
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator import Simulator, SimulatorConfig
  from p3sim_jax.simulator.loading import load_codecs, load_psi

  sim_cfg = SimulatorConfig.from_config(config.simulator)
  vocab = Vocabulary.from_config(config.pretrain.sequence)
  codecs = load_codecs(dict(config.codecs), config.pretrain.sequence, make_reference=ReferenceCodec)
  mesh, rules = sampler_mesh(config)
  model, step = load_psi(config.pretrain, config.workdir, config.step or None, mesh=mesh)
  return Simulator.from_model(model, vocab, codecs, sim_cfg, mesh=mesh, rules=rules), step


def sampler_mesh(config):
  """(mesh, logical-axis rules) the simulator samples under: config.sampler_mesh over this
  process's devices (the rollout config's default when absent), the run's own rules."""
  import math

  import jax

  from experiments.configs.rollout import sampler_mesh as default_mesh
  from p3sim_jax import parallel as sharding_lib

  mesh_cfg = config.get("sampler_mesh", None) or default_mesh()
  devices = jax.local_devices()
  sizes = [int(mesh_cfg[a]) for a in sharding_lib.MESH_AXES]
  if -1 not in sizes and 0 < math.prod(sizes) <= len(devices):
    devices = devices[: math.prod(sizes)]  # a mesh without -1 may use fewer devices (data=1: one)
  mesh = sharding_lib.make_mesh(mesh_cfg, devices)
  return mesh, sharding_lib.rules_from_config(config.pretrain)


def load_rollout_clip(config):
  from data_pipeline.clip_format import load_clip
  from data_pipeline.synthetic import SyntheticConfig, generate_clip
  from p3sim_jax.eval.synthetic import CASE_OVERRIDES, heldout_seed

  c = config.clip
  if c.path:
    return load_clip(c.path), os.path.basename(os.path.normpath(c.path))
  if c.case not in CASE_OVERRIDES:
    raise ValueError(f"clip.case must be one of {sorted(CASE_OVERRIDES)}, got {c.case!r}")
  size = int(config.pretrain.sequence.image_size)
  frames = max(int(c.frames), 1 + int(config.rollout.steps) * int(config.rollout.stride))
  seed = heldout_seed(c.case, int(c.index))
  log.info("generating held-out synthetic clip (%s, seed %d, %d px, %d frames)", c.case, seed, size, frames)
  clip = generate_clip(seed, SyntheticConfig(size=size, frames=frames, **CASE_OVERRIDES[c.case]))
  return clip, f"{c.case}_{int(c.index):03d}"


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

  from p3sim_jax.eval.forward_warp import forward_warp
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


def _rollout_clips(config) -> list:
  """[(clip, name)]: config.clip.count held-out clips from config.clip.index (or the clip at clip.path)."""
  count = int(config.clip.get("count", 1))
  if count < 1:
    raise ValueError(f"clip.count must be >= 1, got {count}")
  if config.clip.path:
    if count != 1:
      raise ValueError("clip.path names one clip: clip.count must be 1")
    return [load_rollout_clip(config)]
  out = []
  for k in range(count):
    c = config.copy_and_resolve_references()
    with c.unlocked():
      c.clip.index = int(config.clip.index) + k
    out.append(load_rollout_clip(c))
  return out


def rollout(config, out_dir: str) -> dict:
  """Roll out config.clip.count clips x config.rollout.futures independent futures each,
  config.batch_items trajectories per batched simulator step (in lockstep). One trajectory
  writes into out_dir and returns its summary; several write into out_dir/<clip>[_future<f>]
  (each when it is done) and return {"trajectories": [summaries], ...}."""
  import numpy as np

  from p3sim_jax.simulator.rollout import step_rollouts
  from p3sim_jax.simulator.teacher_forcing import TeacherForcer

  t_start = time.time()
  sim, ckpt_step = build_simulator(config)
  futures, batch = int(config.rollout.get("futures", 1)), int(config.get("batch_items", 1))
  if futures < 1 or batch < 1:
    raise ValueError(f"rollout.futures and batch_items must be >= 1, got {futures} and {batch}")
  clips = _rollout_clips(config)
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


def p3sim_predictor(config=None, workdir: str | None = None, **unused):
  """Evaluation predictor factory ("p3sim"): a rollout config (ConfigDict, a path, or
  $P3SIM_CONFIG / configs/rollout.py) and a pretraining workdir ($P3SIM_WORKDIR)."""
  from p3sim_jax.simulator.predictor import SimulatorPredictor

  if unused:
    raise TypeError(f"p3sim_predictor: unexpected arguments {sorted(unused)}")
  if config is None or isinstance(config, str):
    config = cli.load_config_file(config or os.environ.get("P3SIM_CONFIG") or cli.config_path("rollout"))
  workdir = workdir or os.environ.get("P3SIM_WORKDIR")
  if workdir:
    config = config.copy_and_resolve_references()
    with config.unlocked():
      config.workdir = workdir
  sim, step = build_simulator(config)
  log.info("p3sim predictor: Psi step %d from %s", step, config.workdir)
  return SimulatorPredictor(
    sim, seed=int(config.predictor.seed), diagnose=bool(config.predictor.get("diagnostics", True))
  )


def _register():
  from p3sim_jax.eval import predictors

  predictors.register("p3sim", p3sim_predictor)


_register()


def main(argv) -> None:
  del argv
  logging.getLogger().setLevel(logging.INFO)
  for h in logging.getLogger().handlers:
    h.addFilter(QuietLibraries())
  config = CONFIG.value
  with config.unlocked():
    cli.set_if_given(config, "workdir", flags.FLAGS.workdir)
    cli.set_if_given(config, "out", flags.FLAGS.out)
  out = config.out or os.path.join(config.workdir, f"rollout_{config.clip.case}_{int(config.clip.index):03d}")
  summary = rollout(config, out)
  print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
  _define_flags()
  cli.run(main)
