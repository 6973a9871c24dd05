"""The pretraining loop: init or resume, step, log, checkpoint, stop on preemption.

Nothing lost, nothing silent: the workdir is locked for the run (workdir_lock.py); resume
falls back to the newest checkpoint that restores (checkpoint.py); SIGTERM and SIGINT save
and exit at the step boundary (preemption.py); every step's loss, gradient norm and new
parameter norm are checked for NaN/inf on device, one step behind so the host never waits,
and before each save, so a poisoned state is never checkpointed (NonFiniteError).

`train(config, workdir, source)` is what experiments.pretrain runs on one CPU and on every
host of a TPU pod alike. `source` is any object with
    next_batch(seq_len) -> dict of global jax.Arrays (docs/interfaces.md "Batches for Psi"),
    get_state() -> JSON-able dict,  set_state(dict),
    vocab_size, num_token_types, type_names  (for checks and per-modality loss names).
"""

from __future__ import annotations

import json
import logging
import time

import jax
import numpy as np

from p3sim_jax import parallel
from p3sim_jax.train import chips, run_config
from p3sim_jax.train import flops as flops_lib
from p3sim_jax.train import heldout as heldout_lib
from p3sim_jax.train import schedule as schedule_lib
from p3sim_jax.train.checkpoint import Checkpointer, check_keep
from p3sim_jax.train.finite import FiniteGuard, NonFiniteError  # noqa: F401  (train raises it; callers import it from here)
from p3sim_jax.train.metrics import MetricsWriter
from p3sim_jax.train.preemption import PreemptionWatch
from p3sim_jax.train.state import TrainSetup, build
from p3sim_jax.train.step import jit_train_step
from p3sim_jax.train.workdir_lock import WorkdirLock


def check_run_settings(config) -> None:
  """Settings that would silently do nothing, or lose checkpoints, fail before anything runs."""
  steps = config.train.steps
  if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
    raise ValueError(f"train.steps must be a positive integer (the step the run stops after), got {steps!r}")
  check_keep(config.checkpoint.keep)
  for k in ("peak_lr", "init_lr", "final_lr"):
    v = config.schedule.get(k)
    if v is not None and not np.isfinite(float(v)):
      raise ValueError(f"schedule.{k} must be finite, got {v}")


def check_batch_values(batch: dict, cfg, global_batch: int, seq_len: int) -> None:
  """Host-side validation of one batch (this process's shards): shapes, ranges, finiteness."""

  def local(a):
    if isinstance(a, jax.Array):
      return np.concatenate([np.asarray(s.data).reshape(-1) for s in a.addressable_shards])
    return np.asarray(a).reshape(-1)

  want = {
    "tokens": (global_batch, seq_len),
    "positions": (global_batch, seq_len, 4),
    "modality": (global_batch, seq_len),
    "loss_weights": (global_batch, seq_len),
  }
  for k, shape in want.items():
    if k not in batch:
      raise KeyError(f"batch is missing {k!r}; has {sorted(batch)}")
    if tuple(batch[k].shape) != shape:
      raise ValueError(f"batch[{k!r}] has shape {tuple(batch[k].shape)}, expected {shape}")
  tok, mod, w, pos = (local(batch[k]) for k in ("tokens", "modality", "loss_weights", "positions"))
  if tok.min() < 0 or tok.max() >= cfg.vocab_size:
    raise ValueError(f"token ids span [{tok.min()}, {tok.max()}], model vocab_size={cfg.vocab_size}")
  if mod.min() < 0 or mod.max() >= cfg.num_token_types:
    raise ValueError(f"modality ids span [{mod.min()}, {mod.max()}], num_token_types={cfg.num_token_types}")
  if not np.isfinite(w).all() or w.min() < 0:
    raise ValueError("loss_weights must be finite and >= 0")
  if pos.min() < 0:
    raise ValueError(f"positions must be >= 0, min is {pos.min()}")


def seq_len_for(config, step: int) -> int:
  d = config.data
  return schedule_lib.seq_len_at(
    step, config.sequence.length, d.final_seq_len, d.final_seq_len_steps, config.schedule.total_steps
  )


def microbatches_for(config, seq_len: int) -> int:
  t = config.train
  if seq_len != config.sequence.length and t.get("final_microbatches", 0):
    return int(t.final_microbatches)
  return int(t.microbatches)


def _train_cfg_for(config, micro: int):
  t = config.train.copy_and_resolve_references()
  with t.unlocked():
    t.microbatches = micro
  return t


# In-process reuse: a second train() with the same config and mesh (a notebook, a test that
# stops and resumes) reuses the built setup and the compiled steps instead of recompiling.
_COMPILED: dict[tuple, tuple[TrainSetup, dict]] = {}


def _compile_key(config) -> str:
  """The config without the fields that change no compiled function (where to stop, how often
  to log and checkpoint), so a resumed run with another train.steps reuses the compile."""
  c = json.loads(config.to_json_best_effort(sort_keys=True))
  for k in ("steps", "log_every"):
    c.get("train", {}).pop(k, None)
  c.pop("checkpoint", None)
  return json.dumps(c, sort_keys=True)


def _setup_and_steps(config, mesh) -> tuple[TrainSetup, dict]:
  key = (
    _compile_key(config),
    mesh.axis_names,
    mesh.devices.shape,
    tuple(d.id for d in mesh.devices.flat),
  )
  if key not in _COMPILED:
    if len(_COMPILED) >= 2:
      _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = (build(config, mesh), {})
  return _COMPILED[key]


def train(config, workdir: str, source, *, mesh=None, heldout=None) -> dict:
  """Train to config.train.steps (resuming from workdir's checkpoints); returns a summary.

  heldout: a p3sim_jax.train.heldout.HeldoutSet, scored every config.heldout.every steps.
  Raises WorkdirLockedError if another run holds the workdir, NonFiniteError on a NaN step."""
  check_run_settings(config)
  with WorkdirLock(workdir):
    watch = PreemptionWatch()  # before anything slow: a Ctrl-C during compile also saves
    try:
      if watch.signalled:  # during start-up (preemption.defer_signals): nothing trained, nothing to save
        logging.warning("%s received before training began: exiting without training", watch.signalled)
        return dict(preempted=True, step=None, workdir=workdir)
      return _train_locked(config, workdir, source, mesh, watch, heldout)
    finally:
      watch.restore()


def _train_locked(config, workdir: str, source, mesh, watch: PreemptionWatch, heldout) -> dict:
  mesh = mesh or parallel.make_mesh(config.mesh)
  setup, step_fns = _setup_and_steps(config, mesh)
  cfg = setup.model_cfg
  gb = int(config.data.global_batch)
  for phase_len in {config.sequence.length, config.data.final_seq_len or config.sequence.length}:
    parallel.check_batch(gb, microbatches_for(config, phase_len), mesh)
  if source.vocab_size > cfg.vocab_size or source.num_token_types > cfg.num_token_types:
    raise ValueError(
      f"data needs vocab {source.vocab_size} / {source.num_token_types} token "
      f"types; model has {cfg.vocab_size} / {cfg.num_token_types}"
    )
  primary = jax.process_index() == 0
  logging.info(
    "mesh %s; %s params (%.1fM); global batch %d",
    dict(mesh.shape),
    f"{cfg.param_count():,}",
    cfg.param_count() / 1e6,
    gb,
  )

  ckpt = Checkpointer.in_workdir(workdir, config.checkpoint)
  if ckpt.latest_step():
    run_config.check_same_model(workdir, config.model, "--config")
  start, state = ckpt.restore_or_init(setup, source, config.seed, primary=primary)
  if primary:  # after the check: it compares against the saved one
    run_config.save(workdir, config)
  steps = int(config.train.steps)
  writer = MetricsWriter(workdir, total_steps=steps, start_step=start, enabled=primary)
  peak = chips.peak_flops_per_device(  # the MFU denominator (0: unknown, no MFU logged)
    mesh.devices.flat[0].device_kind,
    str(config.train.get("chip", "auto")),
    float(config.train.get("peak_flops_per_device", 0.0)),
    local_devices=len(mesh.local_devices),
  )
  names = list(getattr(source, "type_names", [f"type{i}" for i in range(cfg.num_token_types)]))
  t_last, s_last, preempted, summary = None, start, False, {}
  log_every = max(int(config.train.log_every), 1)

  heldout_every = int(config.get("heldout", {}).get("every", 0)) if heldout is not None else 0
  if heldout_every and "heldout" not in step_fns:
    step_fns["heldout"] = heldout_lib.make_eval_fn(setup, int(config.train.ce_chunk))

  guard = FiniteGuard(start or None, closers=(ckpt.close, writer.close))

  checked: set[int] = set()
  for step in range(start, steps):
    t_step = time.time()
    seq_len = seq_len_for(config, step)
    micro = microbatches_for(config, seq_len)
    batch = source.next_batch(seq_len)
    if seq_len not in checked:  # first batch of each length
      check_batch_values(batch, cfg, gb, seq_len)
      checked.add(seq_len)
    if (seq_len, micro) not in step_fns:
      logging.info("compiling train step for seq_len=%d, microbatches=%d", seq_len, micro)
      step_fns[(seq_len, micro)] = jit_train_step(setup, _train_cfg_for(config, micro), config.schedule)
    state, metrics = step_fns[(seq_len, micro)](state, batch)
    s = step + 1
    guard.after_step(s, metrics, now=ckpt.due(s) or s == steps)
    if t_last is None:  # first step: includes compilation
      jax.block_until_ready(metrics)
      summary["first_step_s"] = time.time() - t_step
      t_last, s_last = time.time(), s
    if s % log_every == 0 or s == steps:
      m = jax.device_get(metrics)
      now = time.time()
      scalars = {k: float(v) for k, v in m.items() if np.ndim(v) == 0 and k != "finite"}
      for i, name in enumerate(names[: cfg.num_token_types]):
        if m["per_type_weight"][i] > 0:
          scalars[f"loss/{name}"] = float(m["per_type_loss"][i])
      scalars["seq_len"] = seq_len
      if s > s_last:
        dt = (now - t_last) / (s - s_last)
        fl = flops_lib.flops_per_step(cfg, gb, seq_len)
        scalars.update(step_time_s=dt, tokens_per_s=gb * seq_len / dt, model_flops_per_s=fl / dt)
        if peak > 0:
          scalars["mfu"] = fl / dt / (peak * mesh.size)
      if heldout_every and (s % heldout_every == 0 or s == steps):
        scalars.update(heldout_lib.evaluate(step_fns["heldout"], state["params"], heldout.batches(seq_len), names))
        summary["heldout_loss"] = scalars["heldout/loss"]
      writer.write(s, scalars)
      summary.update(step=s, loss=scalars["loss"])
      t_last, s_last = time.time(), s
    if ckpt.save(s, state, source):
      guard.last_saved = s
    if watch.should_stop(s) or ckpt.reached_preemption(s):
      logging.warning("preemption (%s): checkpointing step %d and exiting", watch.signalled or "notice", s)
      guard.check(s, metrics)
      ckpt.save(s, state, source, force=True)
      preempted = True
      break
  else:
    if steps > start:
      ckpt.save(steps, state, source, force=True)
  ckpt.close()
  png = writer.close()
  summary.update(preempted=preempted, loss_curve=png, workdir=workdir)
  return summary
