"""The NaN guard shared by Psi's pretraining and the tokenizer's training.

A train step returns metrics["finite"]: one on-device boolean for its loss, its gradient norm
and the parameters it produced. The loops read it one step behind (the previous step is done
by then, so the host never waits on the device) and before every save, so a poisoned state is
never checkpointed.
"""

from __future__ import annotations

import jax

PSI_KEYS = ("loss", "grad_norm", "param_norm", "lr")


class NonFiniteError(FloatingPointError):
  """A train step produced a NaN or infinite loss, gradient norm or parameter norm."""


def check_finite(step: int, metrics: dict, last_saved: int | None, keys=PSI_KEYS) -> None:
  """Raise NonFiniteError naming the step unless metrics["finite"] (fetches one scalar).
  `keys`: the metrics the message shows (those present)."""
  if bool(metrics["finite"]):
    return
  m = jax.device_get(metrics)
  values = ", ".join(f"{k}={float(m[k]):.4g}" for k in keys if k in m)
  raise NonFiniteError(
    f"step {step} is not finite ({values}); stopped without saving this state. "
    + (f"The newest checkpoint is step {last_saved}." if last_saved else "No checkpoint was saved.")
  )


class FiniteGuard:
  """A loop's NaN guard: `after_step` reads the previous step's flag (done by now, so the read
  does not stall) and, with `now`, this step's (before a save); `flush` reads the last one.
  On a non-finite step it closes `closers` (the checkpointer, finishing its earlier finite
  saves; the metrics writer) and raises NonFiniteError naming `last_saved`, which the loop
  sets after each save."""

  def __init__(self, last_saved: int | None, closers=(), keys=PSI_KEYS):
    self.last_saved = last_saved
    self._closers, self._keys = tuple(closers), keys
    self._unchecked = None  # (step, metrics) whose finite flag is not yet read

  def check(self, step: int, metrics: dict) -> None:
    try:
      check_finite(step, metrics, self.last_saved, self._keys)
    except NonFiniteError:
      for close in self._closers:
        close()
      raise

  def after_step(self, step: int, metrics: dict, *, now: bool = False) -> None:
    if self._unchecked is not None:
      self.check(*self._unchecked)
    self._unchecked = (step, metrics)
    if now:
      self.check(step, metrics)

  def flush(self) -> None:
    if self._unchecked is not None:
      self.check(*self._unchecked)
