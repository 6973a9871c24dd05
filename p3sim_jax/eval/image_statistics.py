"""Second-order image statistics: the radially averaged power spectrum and its slope.

Natural images have a power spectrum close to 1/f^2 (slope about -2 on log-log axes; Field 1987,
van der Schaaf & van Hateren 1996). A render whose slope is steeper has less fine detail than
a camera image, a shallower one more (sharp edges, stripes). experiments.bench.texture_statistics
relates that slope to the RGB codec's ceiling per texture pattern.
"""

from __future__ import annotations

import numpy as np

LUMA = np.array([0.299, 0.587, 0.114], np.float64)


def radial_power_spectrum(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(frequencies in cycles/pixel, mean power) of the luminance of square frames (N, S, S, 3)
  in [0, 1]: mean removed, Hann-windowed (no edge leakage), averaged over frames and over
  rings of one frequency bin width, from 1/S to the Nyquist frequency 0.5."""
  frames = np.asarray(frames, np.float64)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[1] != frames.shape[2] or frames.shape[1] < 8:
    raise ValueError(f"frames must be square RGB (N, S, S, 3) with S >= 8, got {frames.shape}")
  size = frames.shape[1]
  luma = frames @ LUMA
  luma = luma - luma.mean(axis=(1, 2), keepdims=True)
  window = np.outer(np.hanning(size), np.hanning(size))
  power = (np.abs(np.fft.fftshift(np.fft.fft2(luma * window), axes=(1, 2))) ** 2).mean(axis=0)
  k = np.arange(size) - size // 2
  radius = np.hypot(*np.meshgrid(k, k, indexing="ij"))
  rings = np.round(radius).astype(int)
  n_bins = size // 2
  total = np.bincount(rings.ravel(), power.ravel(), minlength=n_bins + 1)[1 : n_bins + 1]
  count = np.bincount(rings.ravel(), minlength=n_bins + 1)[1 : n_bins + 1]
  return np.arange(1, n_bins + 1) / size, total / np.maximum(count, 1)


def spectral_slope(frames: np.ndarray | None, band: tuple[float, float] = (1 / 32, 0.4), *, spectrum=None) -> float:
  """Least-squares slope of log power against log frequency inside `band` (cycles/pixel), of
  `frames`, or of their radial_power_spectrum when it is given (frames then None)."""
  f, p = spectrum if spectrum is not None else radial_power_spectrum(frames)
  sel = (f >= band[0]) & (f <= band[1]) & (p > 0)
  if sel.sum() < 3:
    raise ValueError(f"band {band} holds fewer than 3 frequency bins at this size")
  return float(np.polyfit(np.log(f[sel]), np.log(p[sel]), 1)[0])


def high_frequency_share(frames: np.ndarray | None, cutoff: float = 0.25, *, spectrum=None) -> float:
  """Fraction of the (ring-summed) luminance power above `cutoff` cycles/pixel (of `frames`, or
  of their given radial_power_spectrum)."""
  f, p = spectrum if spectrum is not None else radial_power_spectrum(frames)
  energy = p * f  # ring power ~ mean power x circumference
  return float(energy[f > cutoff].sum() / max(energy.sum(), 1e-30))
