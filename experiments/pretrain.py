"""Pretrain Psi.

    python -m experiments.pretrain --config experiments/configs/tiny.py --workdir runs/tiny

Resumes automatically from the latest checkpoint in --workdir (so after a preemption the
same command continues). --config.train.steps=N stops after step N; the learning-rate
schedule is set by config.schedule alone, so stopping and resuming changes nothing.

On CPU the process simulates --cpu_devices devices (default 8) so the same sharded program
as on a pod runs here. Multi-host: pass --distributed (TPU pods: every host runs the same
command and jax.distributed.initialize() finds the others; elsewhere also give
--coordinator_address, --num_processes and --process_id, e.g. 2 processes on loopback).
"""

from __future__ import annotations

import json
import logging

from absl import flags

from experiments import cli
from experiments.logging_filters import QuietLibraries

# Flags are defined only when run as a program (_define_flags): tests import this module.
CONFIG = WORKDIR = CPU_DEVICES = DISTRIBUTED = COORD = NPROC = PID = None


def _define_flags():
  global CONFIG, WORKDIR, CPU_DEVICES, DISTRIBUTED, COORD, NPROC, PID
  CONFIG = cli.define_config("tiny")
  WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "Run directory (checkpoints, metrics, PNG); may be gs://.")
  # Applied by cli.run's process set-up (experiments/process_setup.py), before JAX starts.
  CPU_DEVICES = flags.DEFINE_integer("cpu_devices", 8, "Simulated CPU devices (0: leave XLA_FLAGS alone).")
  DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize().")
  COORD = flags.DEFINE_string("coordinator_address", None, "host:port of process 0 (non-TPU).")
  NPROC = flags.DEFINE_integer("num_processes", None, "Number of processes (non-TPU).")
  PID = flags.DEFINE_integer("process_id", None, "This process's index (non-TPU).")


def main(argv):
  del argv
  import jax  # here, not at import: cli.run has deferred SIGINT/SIGTERM by now (see its docstring)

  logging.getLogger().setLevel(logging.INFO)
  for h in logging.getLogger().handlers:
    h.addFilter(QuietLibraries())
  if DISTRIBUTED.value:
    kwargs = {}
    if COORD.value:
      kwargs = dict(coordinator_address=COORD.value, num_processes=NPROC.value, process_id=PID.value)
    jax.distributed.initialize(**kwargs)
  config = CONFIG.value
  from data_pipeline.psi_data import make_heldout, make_source
  from p3sim_jax import parallel
  from p3sim_jax.train.loop import NonFiniteError, train
  from p3sim_jax.train.workdir_lock import WorkdirLockedError

  try:
    mesh = parallel.make_mesh(config.mesh)
    try:
      source = make_source(config, mesh)
      heldout = make_heldout(config, mesh, source)
    except (ValueError, FileNotFoundError) as e:  # the config or its stores, before the workdir is touched
      raise SystemExit(f"error: {e}") from None
    summary = train(config, WORKDIR.value, source, mesh=mesh, heldout=heldout)
  except (WorkdirLockedError, NonFiniteError) as e:  # expected outcomes: a message, not a traceback
    logging.error("%s", e)
    raise SystemExit(f"error: {e}") from None
  except KeyboardInterrupt:  # Ctrl-C before training began (train() itself saves and returns)
    logging.warning("interrupted before training started: nothing to save")
    raise SystemExit(130) from None
  if jax.process_index() == 0:
    print(json.dumps(summary))


if __name__ == "__main__":
  _define_flags()
  cli.run(main, cpu_devices=CPU_DEVICES, defer_signals=True)  # JAX is imported only in main
