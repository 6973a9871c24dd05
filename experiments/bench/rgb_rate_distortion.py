"""Where an RGB tokenizer's PSNR sits against a classical codec at the same bit rate.

  python -m experiments.bench.rgb_rate_distortion [--codec runs/hlq_rgb/codec]

The HLQ RGB tokenizer spends n_codes * log2(prod(levels)) bits per 16x16 patch (4 codes of
64,000 values: 0.249 bits per pixel). This bench encodes the tokenizer config's held-out
synthetic frames with baseline JPEG (PIL, 4:2:0) over a range of qualities and prints
PSNR against bits per pixel (means of the per-frame PSNRs, as train_tokenizer reports),
with the HLQ budget and, given --codec, the codec's own PSNR on the same frames. The last
line is one JSON object. JPEG is the yardstick because its rate-distortion curve is known
everywhere; learned codecs typically match it at a half to a third of its rate.
"""

from __future__ import annotations

import io
import json
import math

import numpy as np
from absl import flags

from experiments import cli

_CONFIG = cli.define_config("hlq_rgb")
_CODEC = flags.DEFINE_string("codec", None, "an HLQ RGB codec directory to place on the curve")
_QUALITIES = flags.DEFINE_list("qualities", ["5", "10", "20", "30", "50", "70", "85", "95"], "JPEG qualities")


def jpeg_point(frames: np.ndarray, quality: int) -> tuple[float, float]:
  """(mean bits per pixel, mean per-frame PSNR in dB) of JPEG at `quality`."""
  from PIL import Image

  bpp, psnrs = [], []
  for f in frames:
    x = np.round(np.clip(f, 0.0, 1.0) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(x).save(buf, format="JPEG", quality=quality)
    bpp.append(8.0 * buf.tell() / (x.shape[0] * x.shape[1]))
    y = np.asarray(Image.open(io.BytesIO(buf.getvalue())), np.float64) / 255.0
    mse = max(float(np.mean((y - f.astype(np.float64)) ** 2)), 1e-12)
    psnrs.append(10.0 * math.log10(1.0 / mse))
  return float(np.mean(bpp)), float(np.mean(psnrs))


def codec_psnr(codec, frames: np.ndarray, batch: int = 16) -> float:
  psnrs = []
  for i in range(0, len(frames), batch):
    x = frames[i : i + batch]
    rec = np.asarray(codec.decode(codec.encode(x)), np.float64)
    mse = np.maximum(np.mean((rec - x) ** 2, axis=(1, 2, 3)), 1e-12)
    psnrs.extend(10.0 * np.log10(1.0 / mse))
  return float(np.mean(psnrs))


def main(argv):
  del argv
  from experiments.train_tokenizer import load_splits

  config = _CONFIG.value
  if config.model.modality != "rgb":
    raise ValueError(f"--config must be an RGB tokenizer config, got {config.model.modality!r}")
  frames = load_splits(config)["heldout"][0]
  m = config.model
  bits = m.n_codes * math.log2(math.prod(m.levels))
  hlq_bpp = bits / (m.patch * m.patch)
  print(
    f"{len(frames)} held-out frames of {frames.shape[1:]}; HLQ budget {bits:.1f} bits per "
    f"{m.patch}x{m.patch} patch = {hlq_bpp:.3f} bits/pixel"
  )
  curve = []
  for q in (int(v) for v in _QUALITIES.value):
    bpp, p = jpeg_point(frames, q)
    curve.append({"quality": q, "bpp": bpp, "psnr": p})
    print(f"  JPEG q={q:3d}: {bpp:6.3f} bits/pixel ({bpp / hlq_bpp:5.1f}x the HLQ budget)  {p:6.2f} dB")
  out = {"frames": int(len(frames)), "hlq_bits_per_patch": bits, "hlq_bpp": hlq_bpp, "jpeg": curve}
  if _CODEC.value:
    from p3sim_jax.tokenizer import load_codec

    out["codec"] = _CODEC.value
    out["codec_psnr"] = codec_psnr(load_codec(_CODEC.value), frames)
    print(f"  HLQ codec:  {hlq_bpp:6.3f} bits/pixel  {out['codec_psnr']:6.2f} dB")
  print(json.dumps(out))


if __name__ == "__main__":
  cli.run(main)
