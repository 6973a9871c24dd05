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
import os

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


def make_source(config, mesh):
  """The data source named by config.data.source."""
  from p3sim_jax import parallel as sharding_lib

  d = config.data
  sharding = sharding_lib.batch_sharding(mesh, sharding_lib.rules_from_config(config))
  if d.source == "synthetic_tokens":
    from p3sim_jax.train.synthetic_tokens import SyntheticTokenSource

    s = d.synthetic
    return SyntheticTokenSource(
      seed=d.seed, global_batch=d.global_batch, grid=s.grid, frames=s.frames, codebook=s.codebook, sharding=sharding
    )
  if d.source == "pipeline":
    from data_pipeline.loader import make_train_loader
    from p3sim_jax.sequence import Vocabulary
    from p3sim_jax.train.curriculum_source import CurriculumSource

    store = str(d.store)
    if "://" not in store and not os.path.exists(store):
      raise FileNotFoundError(
        f"token store {store!r} not found: build it (make quickstart, or "
        f"python -m experiments.preprocess --clips DIR --out {store}) or train on the "
        f"stand-in with --config.data.source=synthetic_tokens"
      )
    vocab = Vocabulary.from_config(config.sequence)
    return CurriculumSource(
      lambda length: make_train_loader(config, mesh, sharding, length=length),
      vocab_size=vocab.vocab_size,
      num_token_types=vocab.num_token_types,
      type_names=vocab.token_type_names,
    )
  raise ValueError(f"unknown data.source {d.source!r} (known: 'pipeline', 'synthetic_tokens')")


def make_heldout(config, mesh, source):
  """The held-out set named by config.heldout (None when heldout.store is empty)."""
  h = config.get("heldout", None)
  if h is None or not h.store or not int(h.every):
    return None
  if config.data.source != "pipeline":
    raise ValueError("config.heldout needs data.source='pipeline' (held-out clips come from a token store)")
  from data_pipeline.loader import make_train_loader
  from data_pipeline.token_store import TokenStore
  from p3sim_jax import parallel as sharding_lib
  from p3sim_jax.train.heldout import HeldoutSet, check_disjoint

  check_disjoint(TokenStore(str(config.data.store)).names, TokenStore(str(h.store)).names)
  hc = config.copy_and_resolve_references()
  with hc.unlocked():
    hc.data.store, hc.data.seed, hc.data.worker_count = str(h.store), int(h.seed), 0
  sharding = sharding_lib.batch_sharding(mesh, sharding_lib.rules_from_config(config))
  return HeldoutSet(lambda length: make_train_loader(hc, mesh, sharding, length=length), int(h.batches))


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
  from p3sim_jax import parallel as sharding_lib
  from p3sim_jax.train.loop import NonFiniteError, train
  from p3sim_jax.train.workdir_lock import WorkdirLockedError

  try:
    mesh = sharding_lib.make_mesh(config.mesh)
    source = make_source(config, mesh)
    summary = train(config, WORKDIR.value, source, mesh=mesh, heldout=make_heldout(config, mesh, source))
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
