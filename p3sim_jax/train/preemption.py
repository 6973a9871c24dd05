"""SIGTERM / JAX preemption notice -> save and exit cleanly at the next step boundary."""

from __future__ import annotations

import logging
import signal

import jax
from jax.experimental import multihost_utils


class PreemptionWatch:
  def __init__(self):
    self.signalled = False
    self._previous = signal.signal(signal.SIGTERM, self._on_sigterm)

  def _on_sigterm(self, signum, frame):
    logging.warning("SIGTERM received: will checkpoint and exit after this step")
    self.signalled = True

  def should_stop(self, step: int) -> bool:
    """True on every process at the same step: the local SIGTERM flag is agreed across
    processes, and JAX's preemption sync point (set up by jax.distributed on TPU pods)
    is consulted too."""
    stop = self.signalled
    try:
      stop = stop or bool(multihost_utils.reached_preemption_sync_point(step))
    except Exception:  # no distributed preemption service (single process / CPU)
      pass
    if jax.process_count() > 1:
      stop = bool(multihost_utils.process_allgather(jax.numpy.asarray(stop)).any())
    return stop

  def restore(self):
    signal.signal(signal.SIGTERM, self._previous)
