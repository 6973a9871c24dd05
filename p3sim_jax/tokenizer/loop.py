"""The tokenizer's training loop: init or resume, step, log, evaluate, checkpoint, stop on
preemption, export the codec.

On Psi's training stack (p3sim_jax/train/, docs/tokenizers.md): config.mesh's mesh and
logical-axis rules (data parallel by default, FSDP with mesh.fsdp > 1), the shared orbax
Checkpointer with the data state, the workdir lock, the preemption watch (SIGTERM / Ctrl-C
checkpoint and exit; the same command resumes), the MetricsWriter and the NaN guard.
Writes to the workdir:
  config.json, metrics.jsonl, tensorboard/, checkpoints/ (a rerun resumes), step_plan.json
  (with train.max_minutes), codec/ (the exported codec: load_codec(path)),
  reconstructions.png (held-out input / full / coarse only), curves.png, summary.json.
"""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import numpy as np
from jax.experimental import multihost_utils

from p3sim_jax import parallel
from p3sim_jax.tokenizer.codec import save_codec
from p3sim_jax.tokenizer.run_setup import check_run_settings, make_setup, perceptual_network
from p3sim_jax.tokenizer.step_plan import measure_step_seconds, plan_steps
from p3sim_jax.tokenizer.train import FINITE_KEYS, evaluate_split, learning_rate
from p3sim_jax.tokenizer.visualize import save_curves, save_reconstruction_grid
from p3sim_jax.train import run_config
from p3sim_jax.train.checkpoint import Checkpointer
from p3sim_jax.train.finite import FiniteGuard
from p3sim_jax.train.metrics import MetricsWriter
from p3sim_jax.train.preemption import PreemptionWatch
from p3sim_jax.train.workdir_lock import WorkdirLock

log = logging.getLogger(__name__)


class RunState:
  """The checkpoint's data item: beside the train state, the training source's iterator state
  (images: grain's iterator and the files skipped; clips: the sampler's generator; a mixture:
  its generator and every source's), the training seconds so far (train.stop_after_minutes
  counts across resumes) and the step plan the run follows. The shared Checkpointer saves it
  through grain's handler, one file per process."""

  def __init__(self, source):
    self.source, self.seconds_before, self.plan = source, 0.0, None
    self._t0 = None

  def start_clock(self) -> None:
    self._t0 = time.time()

  def elapsed(self) -> float:
    return self.seconds_before + (time.time() - self._t0 if self._t0 is not None else 0.0)

  def get_state(self) -> dict:
    return {"source": self.source.get_state(), "train_seconds": self.elapsed(), "step_plan": self.plan}

  def set_state(self, state: dict) -> None:
    self.source.set_state(state["source"])
    self.seconds_before, self.plan = float(state["train_seconds"]), state.get("step_plan")

  def start_prefetch(self) -> None:
    if hasattr(self.source, "start_prefetch"):
      self.source.start_prefetch()


def bad_images(source) -> list[str]:
  """The unreadable images a source (or a mixture's image source) has skipped so far."""
  source = getattr(source, "sources", {}).get("images", source)
  return sorted(getattr(source, "bad_files", ()))


def train(config, build_data) -> dict:
  """Train, evaluate and export; returns the final summary (also in summary.json).

  build_data(config) -> (training source, (held-out x, held-out mask), facts for the summary)
  (data_pipeline.tokenizer_data.build_data); it runs once the workdir is locked and a
  checkpoint's model is checked, so a signal while the data loads also stops the run.

  On Psi's training stack (p3sim_jax/train/): the workdir is locked for the run
  (WorkdirLockedError for a second one); checkpoints are the shared Checkpointer's (async,
  the newest checkpoint.keep kept, a resume falls back to the newest one that restores) with
  the data state beside the train state; SIGTERM, SIGINT or a preemption notice checkpoints
  and returns {"preempted": True, ...} without exporting; a NaN or infinite step raises
  NonFiniteError and is never saved; metrics go through the MetricsWriter."""
  check_run_settings(config)
  mesh = parallel.make_mesh(config.mesh)
  perceptual_params, distance = perceptual_network(config)
  setup = make_setup(config, mesh, distance)
  workdir = os.path.abspath(config.workdir)
  with WorkdirLock(workdir):
    watch = PreemptionWatch()  # before anything slow: a signal while the data loads also stops the run
    try:
      if watch.signalled:  # during start-up (cli.run's defer_signals): nothing trained, nothing to save
        log.warning("%s received before training began: exiting without training", watch.signalled)
        return {"preempted": True, "step": None, "workdir": workdir}
      return _train_locked(config, build_data, workdir, setup, perceptual_params, watch)
    finally:
      watch.restore()


def _train_locked(config, build_data, workdir: str, setup, perceptual_params, watch) -> dict:
  cfg, t, mesh = setup.cfg, config.train, setup.mesh
  primary = jax.process_index() == 0
  local_batch = int(t.batch_size) // jax.process_count()
  log.info(
    "mesh %s (parameters %s); batch %d, %d per process",
    dict(mesh.shape),
    "sharded over fsdp" if setup.params_sharded else "replicated",
    t.batch_size,
    local_batch,
  )
  ckpt = Checkpointer.in_workdir(workdir, config.checkpoint)
  if (
    ckpt.latest_step()
  ):  # before restoring (another model's checkpoint fails as an opaque shape error) and loading data
    run_config.check_same_model(workdir, cfg.to_dict(), "config")
  sampler, heldout, data_facts = build_data(config)
  run = RunState(sampler)
  perceptual_params = setup.put_replicated(perceptual_params)
  start, state = ckpt.restore_or_init(setup, run, config.seed, primary=primary)
  if primary:
    run_config.save(workdir, config)

  def measure(repeats):
    return measure_step_seconds(setup, state, sampler, local_batch, perceptual_params, repeats)

  total_steps, run.plan = plan_steps(config, workdir, measure, run.plan if start else None)
  if start > total_steps:
    log.warning("the checkpoint is at step %d, past this run's %d steps: exporting it as it is", start, total_steps)
  writer = MetricsWriter(
    workdir, total_steps=total_steps, start_step=start, enabled=primary, loss_key="loss/total", loss_curve=False
  )
  images = "images" in data_facts["mix"]

  def run_eval(step):
    te = time.time()
    scalars, _ = evaluate_split(setup.eval_fn, state["params"], *heldout, t.eval_batch_size)
    writer.write(step, {"split": "heldout", **scalars}, progress=False)
    log.info("step %d held-out %s (%.1fs)", step, {k: round(v, 4) for k, v in scalars.items()}, time.time() - te)
    return scalars

  guard = FiniteGuard(start or None, closers=(ckpt.close, writer.close), keys=FINITE_KEYS)

  acc, done, preempted, stop_reason = {}, start, False, ""
  hard = float(t.get("stop_after_minutes", 0.0) or 0.0)
  run.start_clock()
  t_rate = time.time()
  for step in range(start, total_steps):
    batch = setup.global_batch(sampler.sample(local_batch))
    lr = learning_rate(step / total_steps, step, t.lr, t.warmup)
    state, terms = setup.train_step(state, batch, perceptual_params, np.float32(lr))
    done = step + 1
    guard.after_step(done, terms, now=ckpt.due(done) or done == total_steps)
    for k, v in terms.items():
      if k != "finite":
        acc[k] = acc.get(k, 0.0) + v
    if done % t.log_every == 0 or done == total_steps:
      n = max(1, (done - start) % t.log_every or t.log_every)
      rec = {k: float(v) / n for k, v in acc.items()}
      writer.write(
        done,
        {
          "split": "train",
          "lr": lr,
          "progress": done / total_steps,
          "seconds": run.elapsed(),
          "steps_per_s": (done - start) / max(time.time() - t_rate, 1e-9),
          **rec,
          **({"bad_images": len(bad_images(sampler))} if images else {}),
        },
      )
      acc = {}
    if ckpt.save(done, state, run):
      guard.last_saved = done
    if done % t.eval_every == 0 and done != total_steps:
      run_eval(done)
    if watch.should_stop(done) or ckpt.reached_preemption(done):
      log.warning("preemption (%s): checkpointing step %d and exiting", watch.signalled or "notice", done)
      guard.check(done, terms)
      ckpt.save(done, state, run, force=True)
      preempted = True
      break
    if hard and run.elapsed() > 60 * hard and done != total_steps:
      stop_reason = (
        f"stopped at step {done} of {total_steps}: train.stop_after_minutes={hard} reached; the lr schedule "
        f"follows steps, so this codec is not annealed (rerun to resume to step {total_steps})"
      )
      log.warning("%s", stop_reason)
      break
  guard.flush()
  train_seconds = run.elapsed()
  if done > start and ckpt.latest_step() != done:
    ckpt.save(done, state, run, force=True)
  ckpt.close()
  if preempted:  # no export, no summary.json: the run is not finished (make reruns it)
    writer.close()
    return {"preempted": True, "step": done, "planned_steps": total_steps, "workdir": workdir}

  scalars = run_eval(done)
  codec_dir = config.codec_dir or os.path.join(workdir, "codec")
  params = setup.params_state(jax.device_get(state["params"]) if jax.process_count() == 1 else _gather(state))
  _, first = evaluate_split(setup.eval_fn, state["params"], *[a[: t.image_frames] for a in heldout], t.image_frames)
  history = writer.rows()
  writer.close()
  identity = None
  if primary:
    identity = save_codec(codec_dir, cfg, params, meta={"step": done, "heldout": scalars, "workdir": workdir})
    x = heldout[0][: t.image_frames]
    metric = {"rgb": "psnr", "depth": "abs_rel", "flow": "epe"}[cfg.modality]
    save_reconstruction_grid(
      os.path.join(workdir, "reconstructions.png"),
      cfg.modality,
      {"input": x, "full": first["recon"], "coarse only": first["coarse"]},
      title=f"HLQ {cfg.modality}, step {done}: held-out {metric} {scalars[metric]:.4g} "
      f"(coarse only {scalars['coarse_' + metric]:.4g})",
    )
    save_curves(os.path.join(workdir, "curves.png"), history, keys_eval=(metric, "coarse_" + metric))
  summary = {
    "modality": cfg.modality,
    "step": done,
    "train_seconds": train_seconds,
    "stopped_early": bool(stop_reason),
    "stop_reason": stop_reason,
    "planned_steps": total_steps,
    "step_plan": run.plan,
    "codec_dir": os.path.abspath(codec_dir),
    "identity": identity,
    "heldout": scalars,
    **data_facts,
    "bad_images": bad_images(sampler),
    "mesh": dict(mesh.shape),
    "preempted": False,
  }
  if primary:
    with open(os.path.join(workdir, "summary.json"), "w") as f:
      json.dump(summary, f, indent=1)
  log.info("summary %s", summary)
  return summary


def _gather(state):
  """The parameters on every process as host arrays (multi-process: the shards of the others)."""
  return multihost_utils.process_allgather(state["params"], tiled=True)
