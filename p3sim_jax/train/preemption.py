"""SIGTERM, SIGINT (Ctrl-C) or a JAX preemption notice -> save and exit at the next step boundary.

The handlers only set a flag. Python runs signal handlers on the main thread between
bytecodes, so a KeyboardInterrupt raised there could land anywhere, e.g. inside tensorboardX's
queue `put` while its writer thread holds the lock, and hang the process at exit. With the flag,
the loop finishes the step it is in, checkpoints and returns, whatever the signal interrupted.
A second signal means "now": the previous handlers are put back and the signal is re-raised
(Ctrl-C twice gives the usual KeyboardInterrupt, SIGTERM twice the default exit).

Start-up is covered too: an entry point calls `defer_signals()` before its slow imports
(experiments.cli.run(..., defer_signals=True)). Without it, a Ctrl-C in the first seconds
raised KeyboardInterrupt while importing JAX, where it often lands inside JAX's gc callback,
and Python discards an exception raised there ("Exception ignored in _xla_gc_callback"): the
run went on to the end as if nothing had happened. The deferred handlers only record the
signal; the PreemptionWatch adopts it, and train() then returns before compiling anything.
A process that replaces itself during start-up (process_setup's os.execve) would forget a
record made in memory, so the signals are blocked across that step (`held_across_exec`): one
that arrives then stays pending in the kernel, through the exec, until the new process's
`defer_signals` unblocks it and records it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal

SIGNALS = (signal.SIGTERM, signal.SIGINT)
_pending: list[str] = []  # signals recorded by the deferred handlers, for the next PreemptionWatch
_before_deferred: dict = {}  # the handlers defer_signals replaced


def defer_signals() -> None:
  """Until a PreemptionWatch takes over, SIGTERM/SIGINT are only recorded (a second one: now)."""
  for s in SIGNALS:
    previous = signal.signal(s, _record_deferred)
    if previous is not _record_deferred:
      _before_deferred[s] = previous
  # A re-executed process starts with the mask its predecessor held across the exec: a signal
  # that arrived then is pending, and is delivered (and recorded) here.
  signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def exit_if_signalled_during_start_up() -> None:
  """A signal already received ends the process now, by the signal's own default action
  (nothing has started)."""
  if _pending:
    sig = getattr(signal, _pending[0])
    logging.warning("%s received during start-up: exiting before anything started", _pending[0])
    signal.signal(sig, signal.SIG_DFL)
    os.kill(os.getpid(), sig)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [sig])  # delivered now, if it was held


@contextlib.contextmanager
def held_across_exec():
  """Around a step that may replace the process (os.execve), which would lose a record made in
  memory: a signal received before it ends the process now; one arriving during it stays
  pending, blocked, and reaches this process's handlers when the step returns, or the new
  process's `defer_signals` if it exec'd."""
  signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
  try:
    exit_if_signalled_during_start_up()
    yield
  finally:
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def _record_deferred(signum, frame):
  name = signal.Signals(signum).name
  if _pending:
    logging.warning("%s received again during start-up: exiting now", name)
    for s, previous in _before_deferred.items():
      signal.signal(s, previous)
    os.kill(os.getpid(), signum)
    return
  logging.warning("%s received during start-up: will exit before training", name)
  _pending.append(name)


class PreemptionWatch:
  def __init__(self):
    self.signalled: str | None = _pending.pop(0) if _pending else None  # one received during start-up
    _pending.clear()
    replaced = {s: signal.signal(s, self._on_signal) for s in SIGNALS}
    self._previous = {s: _before_deferred.get(s, h) if h is _record_deferred else h for s, h in replaced.items()}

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
    import jax
    from jax.experimental import multihost_utils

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
