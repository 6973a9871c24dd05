"""Sampling filters on known distributions: exactly the right ids survive, draws stay inside."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3sim_jax.sampling import filters
from p3sim_jax.sampling.filters import SamplingSettings

# ids 0..5 with probabilities chosen away from every top-p boundary used below
PROBS = np.array([0.05, 0.30, 0.10, 0.40, 0.15, 0.0], np.float64)  # id 5: outside the range (-inf)
ORDER = [3, 1, 4, 2, 0]  # ids by decreasing probability

# jitted once per shape: eager dispatch would compile every primitive for every shape
filter_logits = jax.jit(filters.filter_logits)
filter_candidates = jax.jit(filters.filter_candidates, static_argnums=2)
sample_candidates = jax.jit(filters.sample_candidates)


def _logits(rows=1):
  with np.errstate(divide="ignore"):
    lg = np.log(PROBS).astype(np.float32)
  return jnp.asarray(np.tile(lg, (rows, 1)))


def _kept(settings, logits=None):
  logits = _logits() if logits is None else logits
  st = filters.settings_arrays(settings, logits.shape[0])
  out = np.asarray(filter_logits(logits, st))
  return [set(np.flatnonzero(np.isfinite(row)).tolist()) for row in out], out


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_top_k_keeps_the_k_most_likely(k):
  kept, _ = _kept(SamplingSettings(temperature=1.0, top_k=k, top_p=1.0))
  assert kept[0] == set(ORDER[:k])


@pytest.mark.parametrize("p,n", [(0.35, 1), (0.5, 2), (0.8, 3), (0.9, 4), (0.97, 5), (1.0, 5)])
def test_top_p_keeps_the_smallest_prefix_reaching_p(p, n):
  # cumulative mass in order: 0.40, 0.70, 0.85, 0.95, 1.00
  kept, _ = _kept(SamplingSettings(temperature=1.0, top_k=0, top_p=p))
  assert kept[0] == set(ORDER[:n])


def test_top_p_applies_to_the_renormalised_top_k():
  # top-2 renormalised: 0.4/0.7 = 0.571, 0.3/0.7 = 0.429; the mass before id 1 is 0.571, so
  # p = 0.55 keeps id 3 only and p = 0.6 keeps both (over all 5 ids p = 0.6 would keep 2 too,
  # but p = 0.55 would also keep 2: the renormalisation is what drops id 1).
  assert _kept(SamplingSettings(top_k=2, top_p=0.55))[0][0] == {3}
  assert _kept(SamplingSettings(top_k=2, top_p=0.6))[0][0] == {3, 1}
  assert _kept(SamplingSettings(top_k=3, top_p=0.9))[0][0] == {3, 1, 4}


def test_temperature_scales_logits_before_top_p():
  # T = 0.5 squares and renormalises: 0.40^2 : 0.30^2 : ... -> top mass 0.16/0.285 = 0.561
  kept, out = _kept(SamplingSettings(temperature=0.5, top_k=0, top_p=0.55))
  assert kept[0] == {3}
  kept, out = _kept(SamplingSettings(temperature=0.5, top_k=0, top_p=0.6))
  assert kept[0] == {3, 1}
  np.testing.assert_allclose(out[0, 3] - out[0, 1], 2 * np.log(0.4 / 0.3), rtol=1e-5)


def test_greedy_and_zero_temperature_keep_only_the_argmax():
  assert _kept(SamplingSettings(greedy=True))[0][0] == {3}
  assert _kept(SamplingSettings(temperature=0.0))[0][0] == {3}


def test_per_row_settings_in_one_call():
  st = SamplingSettings(
    temperature=[1.0, 1.0, 1.0], top_k=[1, 0, 3], top_p=[1.0, 0.8, 1.0], greedy=[False, False, False]
  )
  kept, _ = _kept(st, _logits(3))
  assert kept == [{3}, {3, 1, 4}, {3, 1, 4}]


def test_candidate_path_equals_full_reference_on_random_logits():
  rng = np.random.default_rng(0)
  rows, v = 6, 300
  logits = rng.normal(size=(rows, v)).astype(np.float32) * 3
  logits[:, 250:] = -np.inf  # ids outside the value range
  st = filters.settings_arrays(
    SamplingSettings(
      temperature=rng.uniform(0.3, 2.0, rows),
      top_k=np.array([0, 1, 7, 50, 300, 33]),
      top_p=np.array([0.9, 1.0, 0.5, 0.95, 0.3, 1.0]),
    ),
    rows,
  )
  ref = np.asarray(filter_logits(jnp.asarray(logits), st))
  cap = filters.candidate_cap(st, v)
  cand, ids = filter_candidates(jnp.asarray(logits), st, cap)
  fast = np.full_like(ref, -np.inf)
  np.put_along_axis(fast, np.asarray(ids), np.asarray(cand), axis=1)
  np.testing.assert_array_equal(np.isfinite(fast), np.isfinite(ref))
  np.testing.assert_allclose(fast[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-6)
  # a cap below every row's top_k is exact too
  st2 = filters.settings_arrays(SamplingSettings(top_k=[5, 9, 3, 16, 2, 11], top_p=0.9), rows)
  assert filters.candidate_cap(st2, v) == 16
  cand, ids = filter_candidates(jnp.asarray(logits), st2, 16)
  kept_fast = [set(np.asarray(ids)[r][np.isfinite(np.asarray(cand)[r])].tolist()) for r in range(rows)]
  kept_ref, _ = _kept(SamplingSettings(top_k=[5, 9, 3, 16, 2, 11], top_p=0.9), jnp.asarray(logits))
  assert kept_fast == kept_ref


def test_draws_stay_in_the_kept_set_with_renormalised_frequencies():
  n = 8000
  st = filters.settings_arrays(SamplingSettings(top_k=3, top_p=1.0), n)
  cand, ids = filter_candidates(_logits(n), st, 4)
  keys = jax.random.split(jax.random.key(0), n)
  draws = np.asarray(sample_candidates(keys, cand, ids))
  assert set(np.unique(draws).tolist()) == {3, 1, 4}
  freq = np.array([(draws == i).mean() for i in (3, 1, 4)])
  np.testing.assert_allclose(freq, np.array([0.40, 0.30, 0.15]) / 0.85, atol=0.025)


def test_settings_are_validated():
  with pytest.raises(ValueError, match="top_p"):
    filters.settings_arrays(SamplingSettings(top_p=0.0), 2)
  with pytest.raises(ValueError, match="shape"):
    filters.settings_arrays(SamplingSettings(temperature=[1.0, 1.0, 1.0]), 2)
  with pytest.raises(ValueError, match="finite"):
    filters.settings_arrays(SamplingSettings(temperature=float("nan")), 2)
  with pytest.raises(ValueError, match="integers"):
    filters.settings_arrays(SamplingSettings(top_k=2.5), 2)
