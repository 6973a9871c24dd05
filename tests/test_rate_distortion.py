"""experiments.bench.rgb_rate_distortion's measuring pieces: file-size rates, curves, codebook use."""

import io

import numpy as np
import pytest
from PIL import Image

from experiments.bench import rgb_rate_distortion as rd


def _frames(n=3, size=32):
  yy, xx = np.mgrid[:size, :size] / size
  return np.stack([np.stack([np.sin(6 * xx + i), np.cos(4 * yy), xx * yy], -1) * 0.4 + 0.5 for i in range(n)]).astype(
    np.float32
  )


@pytest.mark.parametrize("fmt", ["jpeg", "webp"])
def test_rates_count_the_whole_file_and_quality_buys_psnr(fmt):
  frames = _frames()
  bpp, dec = rd.encode_decode(frames, fmt, 50)
  x = np.round(frames[0] * 255).astype(np.uint8)
  buf = io.BytesIO()
  Image.fromarray(x).save(buf, format=fmt.upper(), quality=50, **({"method": 6} if fmt == "webp" else {}))
  assert bpp[0] == pytest.approx(8 * buf.tell() / 32**2)  # headers included
  assert dec.shape == frames.shape
  curve = rd.format_curve(frames, fmt, [5, 50, 95])
  assert [p["bpp"] for p in curve] == sorted(p["bpp"] for p in curve)
  assert curve[-1]["psnr"] > curve[0]["psnr"]


def test_read_off_interpolates_and_names_rates_off_the_curve():
  curve = [{"bpp": 0.5, "psnr": 20.0}, {"bpp": 1.0, "psnr": 30.0}]
  assert rd.read_off(curve, 0.75)["value"] == pytest.approx(25.0)
  low = rd.read_off(curve, 0.25)
  assert low["value"] is None and "below the lowest rate (0.500 bpp: 20.000)" in low["note"]
  assert rd.read_off(curve, 2.0)["value"] is None


def test_codebook_usage_perplexity_and_dead_codes():
  codes = np.stack([np.arange(64) % 8, np.zeros(64, int)], -1).reshape(4, 4, 4, 2)
  u = rd.codebook_usage(codes, 16)
  assert u[0]["perplexity"] == pytest.approx(8.0) and u[0]["used"] == 8 and u[0]["dead_fraction"] == 0.5
  assert u[1]["perplexity"] == pytest.approx(1.0) and u[1]["used"] == 1 and u[1]["patches"] == 64


def test_bundled_photos_are_rgb_squares():
  from data_pipeline.images.sample_photos import centre_square, sample_photos

  photos = sample_photos()
  assert len(photos) >= 8  # scikit-image's bundled photos (+ scikit-learn's two)
  x = centre_square(next(iter(photos.values())), 64)
  assert x.shape == (64, 64, 3) and x.dtype == np.float32 and 0 <= x.min() and x.max() <= 1
