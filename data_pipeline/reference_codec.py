"""A training-free patch-local codec with the tokenizer's codec protocol.

It lets preprocessing, the loader, the benchmark and the CPU demo run before (or without)
a trained HLQ: `encode` (B, H, W, C) float32 -> int32 (B, H/p, W/p, n_codes). Code 0 is
the coarse code (the patch mean, quantized per channel, mixed radix); code j >= 1 is the
quantized residual of horizontal band j-1 of the patch against that mean (n_codes bands,
the last implied by the mean). Lossy by design (bands are constant); the HLQ replaces it.

Inputs are mapped to [0, 1] per channel first: rgb as is; depth z -> 1 / (1 + z) with 0 or
non-finite (no measurement) -> 0; flow f -> 0.5 + 0.5 tanh(f / 16 px).
"""

from __future__ import annotations

import numpy as np

CHANNELS = {"rgb": 3, "depth": 1, "flow": 2}


class ReferenceCodec:
  def __init__(self, modality: str, n_codes: int, codebook_size: int, patch: int = 16):
    if modality not in CHANNELS:
      raise ValueError(f"modality must be one of {sorted(CHANNELS)}, got {modality!r}")
    if n_codes < 1 or patch % n_codes:
      raise ValueError(f"n_codes {n_codes} must divide patch {patch} (one band per code)")
    self.modality, self.n_codes, self.codebook_size, self.patch = modality, n_codes, codebook_size, patch
    self.channels = CHANNELS[modality]
    self.levels = int(np.floor(codebook_size ** (1.0 / self.channels) + 1e-9))  # per channel
    if self.levels < 2:
      raise ValueError(f"codebook_size {codebook_size} too small for {self.channels} channels")
    self.identity = f"reference-v2-{modality}-p{patch}-c{n_codes}-K{codebook_size}"
    self._radix = self.levels ** np.arange(self.channels)
    self.res_levels = self.levels - (self.levels % 2 == 0)  # odd: a zero residual is exact

  # -- value maps ---------------------------------------------------------------------
  def _to_unit(self, x: np.ndarray) -> np.ndarray:
    if self.modality == "rgb":
      return np.clip(x, 0.0, 1.0)
    if self.modality == "depth":
      ok = np.isfinite(x) & (x > 0)
      return np.where(ok, 1.0 / (1.0 + np.where(ok, x, 1.0)), 0.0)
    return 0.5 + 0.5 * np.tanh(x / 16.0)

  def _from_unit(self, u: np.ndarray) -> np.ndarray:
    if self.modality == "rgb":
      return np.clip(u, 0.0, 1.0)
    if self.modality == "depth":
      u = np.clip(u, 0.0, 1.0)
      return np.where(u > 0.5 / self.levels, 1.0 / np.maximum(u, 1e-6) - 1.0, 0.0)
    return 16.0 * np.arctanh(np.clip(2.0 * u - 1.0, -0.999, 0.999))

  def _quantize(self, u: np.ndarray, lo: float, hi: float, levels: int) -> np.ndarray:
    q = np.clip(np.round((u - lo) / (hi - lo) * (levels - 1)), 0, levels - 1).astype(np.int64)
    return (q * self._radix).sum(-1)

  def _dequantize(self, code: np.ndarray, lo: float, hi: float, levels: int) -> np.ndarray:
    q = (code[..., None] // self._radix) % self.levels
    return lo + q / (levels - 1) * (hi - lo)

  # -- protocol -------------------------------------------------------------------------
  def _check(self, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 4 or x.shape[-1] != self.channels:
      raise ValueError(f"{self.modality} codec: expected (B, H, W, {self.channels}), got {x.shape}")
    if x.shape[1] % self.patch or x.shape[2] % self.patch:
      raise ValueError(f"{self.modality} codec: H, W {x.shape[1:3]} must be multiples of {self.patch}")
    if self.modality != "depth" and not np.isfinite(x).all():
      raise ValueError(f"{self.modality} codec: input has non-finite values")
    return x.astype(np.float32)

  def encode(self, x) -> np.ndarray:
    x = self._check(x)
    b, h, w, c = x.shape
    p, n = self.patch, self.n_codes
    u = self._to_unit(x).reshape(b, h // p, n, p // n, w // p, p, c)
    bands = u.mean(axis=(3, 5))  # (b, Hp, n, Wp, c)
    bands = bands.transpose(0, 1, 3, 2, 4)  # (b, Hp, Wp, n, c)
    mean = bands.mean(axis=3)
    codes = [self._quantize(mean, 0.0, 1.0, self.levels)]
    for j in range(n - 1):
      codes.append(self._quantize(bands[..., j, :] - mean, -0.5, 0.5, self.res_levels))
    return np.stack(codes, -1).astype(np.int32)

  def _bands(self, codes: np.ndarray, coarse: bool) -> np.ndarray:
    codes = np.asarray(codes, np.int64)
    if codes.ndim != 4 or codes.shape[-1] != self.n_codes:
      raise ValueError(f"{self.modality} codec: codes must be (B, Hp, Wp, {self.n_codes}), got {codes.shape}")
    mean = self._dequantize(codes[..., 0], 0.0, 1.0, self.levels)
    if coarse or self.n_codes == 1:
      return np.repeat(mean[..., None, :], self.n_codes, axis=3)
    res = np.stack(
      [self._dequantize(codes[..., j], -0.5, 0.5, self.res_levels) for j in range(1, self.n_codes)], axis=3
    )
    last = -res.sum(axis=3, keepdims=True)
    return mean[..., None, :] + np.concatenate([res, last], axis=3)

  def _render(self, bands: np.ndarray) -> np.ndarray:
    b, hp, wp, n, c = bands.shape
    p = self.patch
    img = np.broadcast_to(
      bands.transpose(0, 1, 3, 2, 4)[:, :, :, None, :, None, :], (b, hp, n, p // n, wp, p, c)
    ).reshape(b, hp * p, wp * p, c)
    return self._from_unit(img).astype(np.float32)

  def decode(self, codes) -> np.ndarray:
    return self._render(self._bands(codes, coarse=False))

  def decode_coarse(self, codes) -> np.ndarray:
    return self._render(self._bands(codes, coarse=True))


def reference_codecs(seq_cfg) -> dict:
  """One ReferenceCodec per modality of a `sequence` config section (its n_codes, codebook_size
  and patch_size): the codecs preprocessing takes before (or without) trained HLQs."""
  return {m: ReferenceCodec(m, s.n_codes, s.codebook_size, seq_cfg.patch_size) for m, s in seq_cfg.modalities.items()}
