"""How many steps a tokenizer run takes: train.steps, or as many as train.max_minutes' wall-time
budget fits, measured once before training and kept in WORKDIR/step_plan.json and the checkpoint."""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

log = logging.getLogger(__name__)

PLAN_FILE = "step_plan.json"


def measure_step_seconds(setup, state, source, local_batch: int, perceptual_params, repeats: int) -> float:
  """Median wall seconds of one train step (batch sampling included), after a warm-up step
  that compiles. Runs on copies of the state and puts the data source's state back, so the
  run itself is unchanged by the measurement."""
  data_state = source.get_state()
  s = jax.tree.map(jnp.copy, state)  # the step donates its input
  times = []
  try:
    for i in range(repeats + 1):
      t0 = time.perf_counter()
      s, terms = setup.train_step(s, setup.global_batch(source.sample(local_batch)), perceptual_params, np.float32(0.0))
      jax.block_until_ready(terms["loss/total"])
      if i:  # the first one compiled
        times.append(time.perf_counter() - t0)
  finally:
    source.set_state(data_state)
  return float(np.median(times))


def plan_steps(config, workdir: str, measure, recorded: dict | None = None) -> tuple[int, dict]:
  """-> (the number of steps of the run, how it was chosen).

  The learning-rate schedule follows steps, so a codec is a function of its config and data
  alone. With train.max_minutes > 0 the wall-time budget picks the step count once, before
  training: measure(repeats) times train.budget_probe_steps steps, and the run takes as many
  as fit (at most train.steps). The choice is written to WORKDIR/step_plan.json and into every
  checkpoint (`recorded`, the resumed checkpoint's), and reused on resume (same max_minutes and
  cap), so a resumed run finishes the schedule it started.
  """
  t = config.train
  cap = int(t.steps)
  minutes = float(t.max_minutes or 0.0)
  if minutes <= 0:
    return cap, {"by": "train.steps", "steps": cap}
  path = os.path.join(workdir, PLAN_FILE)
  reusable = lambda plan: plan.get("max_minutes") == minutes and plan.get("cap") == cap
  for plan, where in ((_read_json(path), path), (recorded, "the checkpoint")):
    if plan is None:
      continue
    if reusable(plan):
      log.info("step plan from %s: %d steps (budget %.3g min, measured before)", where, plan["steps"], minutes)
      _write_json(path, plan)
      return int(plan["steps"]), plan
    log.warning("the step plan in %s was made for another budget or cap (%s); planning again", where, plan)
  repeats = max(1, int(t.get("budget_probe_steps", 5)))
  seconds = measure(repeats)
  steps = int(max(1, min(cap, (60.0 * minutes) // max(seconds, 1e-9))))
  plan = {
    "by": "train.max_minutes",
    "steps": steps,
    "max_minutes": minutes,
    "cap": cap,
    "measured_step_seconds": seconds,
    "probe_steps": repeats,
  }
  _write_json(path, plan)
  log.info(
    "step plan: %d steps (%.3fs per step measured over %d steps; budget %.3g min, cap %d)%s",
    steps,
    seconds,
    repeats,
    minutes,
    cap,
    "" if steps < cap else ": the cap is the limit",
  )
  return steps, plan


def _read_json(path: str):
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def _write_json(path: str, obj) -> None:
  if jax.process_index() == 0:
    with open(path, "w") as f:
      json.dump(obj, f, indent=1)
