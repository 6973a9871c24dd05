"""Counting XLA compilations, to check that batched steps reuse their compiled shapes.

    with CompileCounter() as compiles:
      sim.step_many(items)
    assert compiles.count == 0          # after a warm-up batch of the same bucketed shapes

Counts every backend compilation in the process while the block runs (any jitted function,
any new shape or static argument), from jax.monitoring's compile-duration event.
"""

from __future__ import annotations

import threading

import jax

BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileCounter:
  def __init__(self):
    self.count, self.seconds = 0, 0.0
    self._lock = threading.Lock()

  def _listener(self, event: str, duration: float, **unused) -> None:
    if event == BACKEND_COMPILE_EVENT:
      with self._lock:
        self.count += 1
        self.seconds += float(duration)

  def __enter__(self) -> CompileCounter:
    jax.monitoring.register_event_duration_secs_listener(self._listener)
    return self

  def __exit__(self, *exc) -> None:
    jax.monitoring.unregister_event_duration_listener(self._listener)
