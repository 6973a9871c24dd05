"""train.finite.FiniteGuard, the training loops' NaN guard: a step's flag is read one step
behind, or at once before a save; a non-finite step closes what the loop holds open and names
the newest checkpoint."""

import numpy as np
import pytest

from p3sim_jax.train.finite import FiniteGuard, NonFiniteError


class _Flag:
  """A step's finite flag that records when it is read (bool() is the read)."""

  def __init__(self, value: bool, reads: list, step: int):
    self.value, self.reads, self.step = value, reads, step

  def __bool__(self):
    self.reads.append(self.step)
    return self.value


def _metrics(step, finite, reads):
  return {"finite": _Flag(finite, reads, step), "loss": np.float32(np.nan if not finite else 1.0)}


def test_each_flag_is_read_one_step_behind_unless_a_save_follows():
  reads = []
  guard = FiniteGuard(None)
  guard.after_step(1, _metrics(1, True, reads))
  assert reads == []  # step 1 may still run on the device
  guard.after_step(2, _metrics(2, True, reads))
  assert reads == [1]
  guard.after_step(3, _metrics(3, True, reads), now=True)  # a save follows: read step 3 now
  assert reads == [1, 2, 3]
  guard.flush()
  assert reads == [1, 2, 3, 3]


def test_a_non_finite_step_closes_the_loop_and_names_the_last_save():
  closed, reads = [], []
  guard = FiniteGuard(4, closers=(lambda: closed.append("ckpt"), lambda: closed.append("writer")))
  guard.after_step(5, _metrics(5, True, reads))
  guard.last_saved = 5
  guard.after_step(6, _metrics(6, False, reads))
  assert closed == []  # step 6 not read yet
  with pytest.raises(NonFiniteError, match=r"step 6 is not finite \(loss=nan\).*newest checkpoint is step 5"):
    guard.flush()
  assert closed == ["ckpt", "writer"]
