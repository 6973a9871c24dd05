"""Random-kill loop: pretraining killed at N random moments resumes bit-exact.

    nice -n 10 python -m experiments.bench.faults [--faults 21] [--steps 9] [--workdir DIR]

Builds a small token store (fake clips at the tiny config's 128 px through the reference
codecs), runs `experiments.pretrain` with experiments/configs/tiny.py once without
interruption (the reference), then runs the same command in a second workdir and kills it
N times at random moments (cycling SIGKILL, SIGTERM, SIGINT; uniform over the reference's
wall time, so kills land in start-up, compile, steps, checkpoint writes and the sequence-length
curriculum switch), restarting it after each kill, and once more at the end if it has not
finished. A run that reaches the last step through its faults is compared and removed, so
every fault lands on a run with steps left (not on the start-up of a finished one). A fault
is survived when the run after it resumes without error, a SIGTERM/SIGINT exits 0 within
--grace seconds, and every loss, gradient norm and learning rate logged so far
equals the reference's bit for bit. The schedule is shortened so the 1024 -> 2048 switch
happens inside the run. Prints `faults_survived / faults_injected` and, last, a JSON line.
Slow (every restart recompiles): run it niced.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
from absl import flags

from experiments import cli

flags.DEFINE_integer("faults", 21, "kills to inject (>= 20 for the claim in docs/training.md §2)")
flags.DEFINE_integer("steps", 12, "train.steps (the last third at the final sequence length)")
flags.DEFINE_integer("seed", 0, "seed of the kill times and signals")
flags.DEFINE_float("grace", 60.0, "seconds a SIGTERM/SIGINT'd run may take to save and exit")
flags.DEFINE_string("workdir", None, "where to put the store and the runs (default: a temporary directory)")
FLAGS = flags.FLAGS

SIGNALS = (signal.SIGKILL, signal.SIGTERM, signal.SIGINT)
COMPARED = ("loss", "grad_norm", "lr", "param_norm", "seq_len")


def build_store(root: str) -> str:
  from data_pipeline.preprocess import preprocess
  from data_pipeline.random_clips import write_random_clips
  from data_pipeline.reference_codec import reference_codecs
  from experiments.configs import tiny

  store = os.path.join(root, "store")
  if not os.path.exists(os.path.join(store, "index.json")):
    config = tiny.get_config()
    write_random_clips(os.path.join(root, "clips"), 8, size=config.sequence.image_size, frames=(6, 7, 8))
    preprocess(os.path.join(root, "clips"), store, reference_codecs(config.sequence), config.sequence)
  return store


def pretrain_command(store: str, workdir: str, steps: int) -> list[str]:
  overrides = {
    "data.store": store,
    "train.steps": steps,
    "train.log_every": 1,
    "schedule.total_steps": steps,
    "schedule.warmup_steps": max(1, steps // 6),
    "schedule.decay_steps": max(1, steps // 3),
    "data.final_seq_len_steps": max(1, steps // 3),
    "checkpoint.every": 2,
    "checkpoint.keep": 2,
  }
  return [
    sys.executable,
    "-m",
    "experiments.pretrain",
    "--config",
    "experiments/configs/tiny.py",
    f"--workdir={workdir}",
    *(f"--config.{k}={v}" for k, v in overrides.items()),
  ]


def rows(workdir: str) -> dict[int, dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return {}
  return {r["step"]: r for r in map(json.loads, open(path)) if r}


def mismatches(got: dict[int, dict], want: dict[int, dict]) -> list[str]:
  out = []
  for s, r in got.items():
    for k in COMPARED:
      if s not in want or r.get(k) != want[s].get(k):
        out.append(f"step {s} {k}: {r.get(k)!r} vs reference {want.get(s, {}).get(k)!r}")
  return out


def cached_env(root: str) -> dict:
  """JAX's persistent compilation cache under root: restarts load the compiled steps instead
  of compiling again (minutes on a busy 2-core host); the executables, and so the losses,
  are the same either way."""
  return dict(
    os.environ,
    JAX_COMPILATION_CACHE_DIR=os.path.join(root, "jax_cache"),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
  )


def run_to_end(cmd: list[str], log_path: str, env: dict) -> tuple[int, float]:
  t0 = time.time()
  with open(log_path, "ab") as log:
    rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
  return rc, time.time() - t0


def main(argv):
  del argv
  root = FLAGS.workdir or tempfile.mkdtemp(prefix="faults_")
  os.makedirs(root, exist_ok=True)
  store = build_store(root)
  env = cached_env(root)
  ref_dir, run_dir = os.path.join(root, "reference"), os.path.join(root, "faulted")
  if max(rows(ref_dir), default=0) < FLAGS.steps:
    rc, wall = run_to_end(pretrain_command(store, ref_dir, FLAGS.steps), os.path.join(root, "reference.log"), env)
    if rc:
      raise SystemExit(f"reference run failed (rc {rc}); see {root}/reference.log")
  else:
    wall = float(json.load(open(os.path.join(root, "reference_wall.json"))))
  json.dump(wall, open(os.path.join(root, "reference_wall.json"), "w"))
  reference = rows(ref_dir)
  print(f"reference: {len(reference)} steps in {wall:.0f}s ({root})", flush=True)

  rng = np.random.default_rng(FLAGS.seed)
  cmd = pretrain_command(store, run_dir, FLAGS.steps)
  log_path = os.path.join(root, "faulted.log")
  survived, injected, finished_early, completed_runs = 0, 0, 0, 0
  span = wall  # kill times are drawn over this; shrinks to a restarted run's length once one is seen
  attempts = 0
  while injected < FLAGS.faults and attempts < 3 * FLAGS.faults:
    attempts += 1
    i = injected
    sig = SIGNALS[i % len(SIGNALS)]
    delay = float(rng.uniform(0.0, span))
    offset = os.path.getsize(log_path) if os.path.exists(log_path) else 0
    t_start = time.time()
    with open(log_path, "ab") as log:
      proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
      try:
        proc.wait(timeout=delay)
      except subprocess.TimeoutExpired:
        pass
      if proc.returncode is None:
        proc.send_signal(sig)
        t_sig = time.time()
        try:
          rc = proc.wait(timeout=FLAGS.grace)
        except subprocess.TimeoutExpired:
          proc.kill()
          rc = proc.wait()
          rc_note = f"did not exit within {FLAGS.grace:.0f}s"
        else:
          rc_note = ""
        exit_s = time.time() - t_sig
      else:  # finished before the kill: start the run over, so every fault hits a live run
        finished_early += 1
        span = min(span, time.time() - t_start)
        rc, exit_s, rc_note = proc.returncode, 0.0, "finished before the signal"
    problems = mismatches(rows(run_dir), reference)
    if rc_note == "finished before the signal":  # no fault was injected; the run must still match
      print(
        f"run finished in {time.time() - t_start:.0f}s before the signal (redrawn){': ' + problems[0] if problems else ''}"
      )
      shutil.rmtree(run_dir)  # a fresh run for the next fault
      continue
    injected += 1
    if rc_note:
      problems.append(rc_note)
    # 0: saved and exited; -SIGTERM / 130 (Ctrl-C): signalled before training began (nothing to save)
    with open(log_path, "rb") as f:
      f.seek(offset)
      # Ctrl-C while Python is still importing: the interpreter's own KeyboardInterrupt exit
      during_import = sig == signal.SIGINT and rc == 1 and b"KeyboardInterrupt" in f.read()
    if sig != signal.SIGKILL and rc not in (0, -sig, 130) and not rc_note and not during_import:
      problems.append(f"exit code {rc} after {signal.Signals(sig).name}")
    if sig == signal.SIGKILL and rc not in (-signal.SIGKILL, 0):
      problems.append(f"exit code {rc}")
    ok = not problems
    survived += ok
    done = max(rows(run_dir), default=0)
    print(
      f"fault {i + 1}/{FLAGS.faults}: {signal.Signals(sig).name} at {delay:5.1f}s -> rc {rc} in {exit_s:.1f}s, "
      f"logged through step {done}: {'ok' if ok else 'FAILED ' + '; '.join(problems[:3])}",
      flush=True,
    )
    if done >= FLAGS.steps:  # checked above against the reference; the next fault gets a fresh run
      completed_runs += 1
      shutil.rmtree(run_dir)
  rc, _ = run_to_end(cmd, log_path, env)  # finish whatever the last kill left
  final = rows(run_dir)
  final_ok = rc == 0 and sorted(final) == sorted(reference) and not mismatches(final, reference)
  print(f"final resume: rc {rc}, steps {min(final, default=0)}..{max(final, default=0)}, bit-exact: {final_ok}")
  print(f"faults_survived / faults_injected = {survived} / {injected}")
  print(
    json.dumps(
      {
        "faults_survived": survived,
        "faults_injected": injected,
        "final_bit_exact": final_ok,
        "finished_before_signal": finished_early,
        "runs_completed_through_faults": completed_runs,
        "reference_wall_s": wall,
        "workdir": root,
      }
    )
  )
  if survived < injected or not final_ok:
    raise SystemExit(1)


if __name__ == "__main__":
  cli.run(main)
