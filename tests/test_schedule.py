"""WSD learning rate and sequence-length curriculum at chosen steps."""

import numpy as np
import pytest

from p3sim_jax.train.schedule import seq_len_at, wsd


def test_wsd_linear_values_at_chosen_steps():
  lr = wsd(peak=3e-4, total_steps=1000, warmup_steps=100, decay_steps=200)
  got = [float(lr(s)) for s in (0, 50, 100, 500, 799, 800, 900, 1000, 1200)]
  want = [0.0, 1.5e-4, 3e-4, 3e-4, 3e-4, 3e-4, 1.5e-4, 0.0, 0.0]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-12)


def test_wsd_cosine_and_final_value():
  lr = wsd(peak=1.0, total_steps=100, warmup_steps=0, decay_steps=50, final_value=0.1, decay="cosine")
  np.testing.assert_allclose(float(lr(0)), 1.0)
  np.testing.assert_allclose(float(lr(75)), 0.1 + 0.9 * 0.5, rtol=1e-5)  # half-way
  np.testing.assert_allclose(float(lr(100)), 0.1, rtol=1e-5)


def test_paper_schedule_and_curriculum():
  total = 1_500_000
  lr = wsd(peak=3e-4, total_steps=total, warmup_steps=2000, decay_steps=100_000)
  np.testing.assert_allclose(float(lr(1_399_999)), 3e-4, rtol=1e-6)
  np.testing.assert_allclose(float(lr(1_450_000)), 1.5e-4, rtol=1e-4)
  assert seq_len_at(0, 4096, 8192, 20_000, total) == 4096
  assert seq_len_at(1_479_999, 4096, 8192, 20_000, total) == 4096
  assert seq_len_at(1_480_000, 4096, 8192, 20_000, total) == 8192
  assert seq_len_at(1_480_000, 4096, 0, 0, total) == 4096


def test_wsd_rejects_inconsistent_lengths():
  with pytest.raises(ValueError, match="total_steps"):
    wsd(peak=1.0, total_steps=10, warmup_steps=8, decay_steps=5)
