"""SIGTERM, SIGINT (Ctrl-C) or a JAX preemption notice -> save and exit at the next step boundary.

The handlers only set a flag. Python runs signal handlers on the main thread between
bytecodes, so a KeyboardInterrupt raised there could land anywhere, e.g. inside tensorboardX's
queue `put` while its writer thread holds the lock, and hang the process at exit. With the flag,
the loop finishes the step it is in, checkpoints and returns, whatever the signal interrupted.
A second signal means "now": the previous handlers are put back and the signal is re-raised
(Ctrl-C twice gives the usual KeyboardInterrupt, SIGTERM twice the default exit).
"""

from __future__ import annotations

import logging
import os
import signal

import jax
from jax.experimental import multihost_utils

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class PreemptionWatch:
  def __init__(self):
    self.signalled: str | None = None
    self._previous = {s: signal.signal(s, self._on_signal) for s in SIGNALS}

  def _on_signal(self, signum, frame):
    name = signal.Signals(signum).name
    if self.signalled:
      logging.warning("%s received again: exiting now, without a checkpoint", name)
      self.restore()
      os.kill(os.getpid(), signum)
      return
    logging.warning("%s received: will checkpoint and exit after this step", name)
    self.signalled = name

  def should_stop(self, step: int) -> bool:
    """True on every process at the same step: the local signal flag is agreed across
    processes, and JAX's preemption sync point (set up by jax.distributed on TPU pods)
    is consulted too."""
    stop = bool(self.signalled)
    try:
      stop = stop or bool(multihost_utils.reached_preemption_sync_point(step))
    except Exception:  # no distributed preemption service (single process / CPU)
      pass
    if jax.process_count() > 1:
      stop = bool(multihost_utils.process_allgather(jax.numpy.asarray(stop)).any())
    return stop

  def restore(self):
    for s, previous in self._previous.items():
      signal.signal(s, previous)
    self._previous = {}
