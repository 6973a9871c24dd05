"""PSNR and SSIM against independent computations (NumPy by hand, scikit-image)."""

import jax.numpy as jnp
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from p3sim_jax.eval import image_metrics


@pytest.fixture(scope="module")
def pair():
  r = np.random.RandomState(0)
  # Structured content (gradients + edges) plus noise, so SSIM is far from 0 and 1.
  yy, xx = np.mgrid[0:40, 0:48] / 40.0
  base = np.stack([xx, yy, (xx > 0.6) * 0.8 + 0.1], -1)
  target = np.clip(base + r.normal(0, 0.05, base.shape), 0, 1).astype(np.float32)
  pred = np.clip(target + r.normal(0, 0.1, base.shape) + 0.03, 0, 1).astype(np.float32)
  return pred, target


def test_psnr_matches_hand_computation(pair):
  pred, target = pair
  mse = np.mean((pred.astype(np.float64) - target) ** 2)
  assert float(image_metrics.psnr(jnp.asarray(pred), jnp.asarray(target))) == pytest.approx(
    10 * np.log10(1 / mse), abs=1e-4
  )


def test_psnr_masked_is_psnr_of_the_masked_pixels(pair):
  pred, target = pair
  mask = np.zeros(pred.shape[:2], bool)
  mask[5:20, 10:30] = True
  mse = np.mean((pred[mask].astype(np.float64) - target[mask]) ** 2)
  got = float(image_metrics.psnr(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask)))
  assert got == pytest.approx(10 * np.log10(1 / mse), abs=1e-4)
  empty = image_metrics.psnr(jnp.asarray(pred), jnp.asarray(target), jnp.zeros(mask.shape, bool))
  assert np.isnan(float(empty))


def test_psnr_fixed_values():
  # 0.5 everywhere vs 0: MSE 0.25 -> 10 log10(4) = 6.0206 dB.
  a, b = jnp.full((8, 8, 3), 0.5), jnp.zeros((8, 8, 3))
  assert float(image_metrics.psnr(a, b)) == pytest.approx(6.0206, abs=1e-4)
  assert np.isinf(float(image_metrics.psnr(a, a)))


def test_ssim_matches_scikit_image(pair):
  pred, target = pair
  want = structural_similarity(pred.astype(np.float64), target.astype(np.float64), channel_axis=-1, data_range=1.0)
  got = float(image_metrics.ssim(jnp.asarray(pred), jnp.asarray(target)))
  assert 0.2 < want < 0.95
  assert got == pytest.approx(want, abs=2e-5)


def test_ssim_map_matches_scikit_image_full_map(pair):
  pred, target = pair
  _, full = structural_similarity(
    pred.astype(np.float64), target.astype(np.float64), channel_axis=-1, data_range=1.0, full=True
  )
  got = np.asarray(image_metrics.ssim_map(jnp.asarray(pred), jnp.asarray(target)))
  np.testing.assert_allclose(got, full[3:-3, 3:-3], atol=5e-5)
  # The masked mean over a region equals the mean of skimage's map at those window centres.
  mask = np.zeros(pred.shape[:2], bool)
  mask[10:30, 5:25] = True
  got_masked = float(image_metrics.ssim(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask)))
  inner = mask[3:-3, 3:-3]
  assert got_masked == pytest.approx(full[3:-3, 3:-3][inner].mean(), abs=5e-5)


def test_batched_equals_per_image(pair):
  pred, target = pair
  P = jnp.stack([jnp.asarray(pred), jnp.asarray(target)])
  T = jnp.stack([jnp.asarray(target), jnp.asarray(target)])
  s = np.asarray(image_metrics.ssim(P, T))
  assert s.shape == (2,)
  assert s[1] == pytest.approx(1.0, abs=1e-6)
  assert s[0] == pytest.approx(float(image_metrics.ssim(jnp.asarray(pred), jnp.asarray(target))), abs=1e-6)


def test_ssim_rejects_tiny_images():
  with pytest.raises(ValueError, match="at least 7x7"):
    image_metrics.ssim(jnp.zeros((5, 5, 3)), jnp.zeros((5, 5, 3)))
