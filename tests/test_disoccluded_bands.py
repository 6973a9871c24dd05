"""p3sim_jax.eval.disoccluded_bands: disoccluded pixels banded by distance to the covisible ones."""

import numpy as np
import pytest

from p3sim_jax.eval.covisible_gap import pooled_psnr
from p3sim_jax.eval.disoccluded_bands import BAND_EDGES, band_errors, band_index


def _left_half_covisible(w=40):
  cov = np.zeros((8, w), bool)
  cov[:, :10] = True
  return cov, ~cov


def test_bands_follow_the_distance_to_the_covisible_pixels():
  cov, dis = _left_half_covisible()
  band = band_index(cov, dis)
  assert np.all(band[cov] == -1)
  # column 10 + k is k + 1 px from column 9: bands (0, 2], (2, 4], (4, 8], (8, 16], > 16
  expected = {10: 0, 11: 0, 12: 1, 13: 1, 14: 2, 17: 2, 18: 3, 25: 3, 26: 4, 39: 4}
  for col, b in expected.items():
    assert np.all(band[:, col] == b), (col, band[0, col])


def test_no_covisible_pixel_puts_every_hole_in_the_last_band():
  dis = np.ones((4, 4), bool)
  assert np.all(band_index(~dis, dis) == len(BAND_EDGES) - 2)


def test_band_errors_pool_to_the_region_psnr():
  rng = np.random.default_rng(0)
  cov, dis = _left_half_covisible()
  target = rng.random((8, 40, 3))
  pred = np.clip(target + rng.normal(0, 0.1, target.shape), 0, 1)
  band = band_index(cov, dis)
  e = band_errors(pred, target, band, len(BAND_EDGES) - 1)
  assert e[:, 1].sum() == 3 * dis.sum()  # every disoccluded value counted once
  whole = ((pred - target) ** 2)[dis].sum()
  assert np.isclose(e[:, 0].sum(), whole)
  assert np.isclose(pooled_psnr(*e.sum(0)), pooled_psnr(whole, 3 * int(dis.sum())))
  # a perfect prediction in one band only: that band's error is 0
  fixed = np.where((band == 1)[..., None], target, pred)
  assert band_errors(fixed, target, band, len(BAND_EDGES) - 1)[1, 0] == 0.0


def test_bad_masks_are_refused():
  cov, dis = _left_half_covisible()
  with pytest.raises(ValueError, match="covisible and disoccluded"):
    band_index(cov, cov)
  with pytest.raises(ValueError, match="matching"):
    band_index(cov, dis[:, :5])
  with pytest.raises(ValueError, match="must match"):
    band_errors(np.zeros((8, 40, 3)), np.zeros((8, 40, 3)), band_index(cov, dis)[:, :5], 5)
