"""Image statistics (power-spectrum slope, high-frequency share), the codec ceiling, and the
synthetic world's texture-pattern subsets (experiments.bench.texture_statistics)."""

import numpy as np
import pytest

from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.textures import PATTERNS
from p3sim_jax.eval.codec_ceiling import ceiling
from p3sim_jax.eval.image_statistics import high_frequency_share, spectral_slope


def _power_law_noise(alpha: float, size: int = 128, n: int = 4, seed: int = 0) -> np.ndarray:
  """Gray frames whose power spectrum is 1/f^alpha (random phases)."""
  rng = np.random.default_rng(seed)
  k = np.fft.fftfreq(size)
  f = np.hypot(*np.meshgrid(k, k, indexing="ij"))
  f[0, 0] = 1.0
  amp = f ** (-alpha / 2)
  amp[0, 0] = 0.0
  out = []
  for _ in range(n):
    x = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.uniform(size=(size, size)))))
    x = 0.5 + 0.15 * x / x.std()
    out.append(np.repeat(x[..., None], 3, axis=-1))
  return np.stack(out)


@pytest.mark.parametrize("alpha", [0.0, 1.0, 2.0, 3.0])
def test_spectral_slope_recovers_the_power_law(alpha):
  assert spectral_slope(_power_law_noise(alpha)) == pytest.approx(-alpha, abs=0.25)


def test_high_frequency_share_orders_white_above_pink_noise():
  white, natural = _power_law_noise(0.0), _power_law_noise(2.0)
  assert high_frequency_share(white) > 0.5 and high_frequency_share(natural) < 0.25


def test_statistics_reject_non_square_or_gray_frames():
  with pytest.raises(ValueError, match="square RGB"):
    spectral_slope(np.zeros((2, 32, 48, 3)))
  with pytest.raises(ValueError, match="square RGB"):
    spectral_slope(np.zeros((2, 32, 32)))


class _NoisyCodec:
  """decode(encode(x)) = x + a fixed offset: PSNR = -20 log10(offset) exactly."""

  def __init__(self, offset):
    self.offset = offset

  def encode(self, x):
    return np.asarray(x)

  def decode(self, codes):
    return codes + self.offset


def test_codec_ceiling_is_the_reconstruction_psnr():
  frames = np.full((3, 16, 16, 3), 0.5, np.float32)
  r = ceiling(_NoisyCodec(0.1), frames, lpips=lambda a, b: float(np.abs(a - b).mean()))
  assert r["psnr"] == pytest.approx(20.0, abs=1e-3) and r["lpips"] == pytest.approx(0.1, abs=1e-6)
  assert r["frames"] == 3
  with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
    ceiling(_NoisyCodec(0.1), frames[..., 0], lpips=None)


def test_pattern_subsets_are_validated_and_set_the_texture_statistics():
  with pytest.raises(ValueError, match="patterns"):
    SyntheticConfig(patterns=("plaid",))
  with pytest.raises(ValueError, match="patterns"):
    SyntheticConfig(patterns=())
  small = dict(size=64, frames=2)
  default = generate_clip(3, SyntheticConfig(**small))
  explicit = generate_clip(3, SyntheticConfig(**small, patterns=PATTERNS))
  np.testing.assert_array_equal(default.rgb, explicit.rgb)  # the default is the full set, same draws
  # (textures draw from the scene's random stream, so other patterns give other scenes too)
  smooth = [generate_clip(s, SyntheticConfig(**small, patterns=("gradient",))) for s in (3, 4, 5)]
  sharp = [generate_clip(s, SyntheticConfig(**small, patterns=("stripes",))) for s in (3, 4, 5)]
  flat = np.concatenate([np.asarray(c.rgb, np.float32) for c in smooth])
  edgy = np.concatenate([np.asarray(c.rgb, np.float32) for c in sharp])
  assert high_frequency_share(edgy) > 1.5 * high_frequency_share(flat)  # measured: 0.097 vs 0.055
  assert spectral_slope(edgy) > spectral_slope(flat) + 0.2  # -2.23 vs -2.72


def test_statistics_from_a_given_spectrum_equal_those_from_the_frames():
  from p3sim_jax.eval.image_statistics import radial_power_spectrum

  frames = _power_law_noise(1.5, size=64, n=2)
  spectrum = radial_power_spectrum(frames)
  assert spectral_slope(None, spectrum=spectrum) == spectral_slope(frames)
  assert high_frequency_share(None, spectrum=spectrum) == high_frequency_share(frames)
