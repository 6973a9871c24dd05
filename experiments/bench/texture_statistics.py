"""How much of the RGB codec's gap comes from the synthetic world's textures.

    python -m experiments.bench.texture_statistics --codec runs/quickstart/hlq_rgb/codec \
        [--clips 12] [--frames 4] [--out runs/quickstart/texture_statistics.png]

Renders procedural clips of the same seeds (from 6,000,000: never trained on, apart from the
benchmark's) once with the world's mix of texture patterns and once per single pattern
(SyntheticConfig.patterns: checker, noise, stripes, gradient; textures draw from the scene's
random stream, so the scenes differ between sets too: compare averages over --clips). For each set it prints the
luminance power spectrum's slope (natural images: about -2), the share of power above 0.25
cycles/pixel, and the codec's ceiling (PSNR and LPIPS of decode(encode(x))), so a reader sees
which texture statistic costs the codec what. Writes a PNG (a frame per set, its codec
reconstruction, and the spectra) and, last, a JSON line.
"""

from __future__ import annotations

import json
import time

import numpy as np
from absl import app, flags

from data_pipeline.synthetic.textures import PATTERNS

CODEC = flags.DEFINE_string("codec", None, "RGB codec directory (p3sim_jax.tokenizer.load_codec)", required=True)
CLIPS = flags.DEFINE_integer("clips", 12, "procedural clips per texture set")
FRAMES = flags.DEFINE_integer("frames", 4, "frames per clip (evenly spaced)")
SEED = flags.DEFINE_integer("seed", 6_000_000, "seed of the first clip (the same scenes in every set)")
SIZE = flags.DEFINE_integer("size", 128, "render size (the codec's training size)")
OUT = flags.DEFINE_string("out", "", "PNG path (empty: none)")

SETS = {"mix": PATTERNS, **{p: (p,) for p in PATTERNS}}


def render_set(patterns: tuple[str, ...], size: int) -> np.ndarray:
  from data_pipeline.synthetic import SyntheticConfig, generate_clip

  world = SyntheticConfig(size=size, patterns=patterns)
  out = []
  for i in range(CLIPS.value):
    rgb = generate_clip(SEED.value + i, world).rgb
    idx = np.linspace(0, len(rgb) - 1, FRAMES.value).round().astype(int)
    out.append(np.asarray(rgb[idx], np.float32))
  return np.concatenate(out)


def write_figure(path: str, examples: dict, spectra: dict) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  names = list(examples)
  fig, axes = plt.subplots(2, len(names) + 1, figsize=(2.4 * (len(names) + 1), 5))
  for j, name in enumerate(names):
    frame, rec = examples[name]
    axes[0, j].imshow(frame)
    axes[0, j].set_title(name)
    axes[1, j].imshow(rec)
    axes[1, j].set_title("codec")
    for a in axes[:, j]:
      a.axis("off")
  ax = axes[0, -1]
  for name, (f, p) in spectra.items():
    ax.loglog(f, p / p[0], label=name)
  ax.loglog(f, (f / f[0]) ** -2.0, "k--", label="1/f^2")
  ax.set_xlabel("cycles / pixel")
  ax.legend(fontsize=6)
  axes[1, -1].axis("off")
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def main(argv):
  del argv
  from p3sim_jax.eval.codec_ceiling import ceiling, reconstruct
  from p3sim_jax.eval.image_statistics import high_frequency_share, radial_power_spectrum, spectral_slope
  from p3sim_jax.eval.lpips import LPIPS
  from p3sim_jax.tokenizer import load_codec

  if CLIPS.value < 1 or FRAMES.value < 1:
    raise app.UsageError("--clips and --frames must be >= 1")
  codec = load_codec(CODEC.value)
  size = SIZE.value
  lpips = LPIPS()
  rows, examples, spectra = [], {}, {}
  for name, patterns in SETS.items():
    t0 = time.time()
    frames = render_set(patterns, size)
    spectra[name] = spectrum = radial_power_spectrum(frames)  # one FFT pass serves both statistics
    r = dict(
      set=name,
      spectral_slope=spectral_slope(None, spectrum=spectrum),
      high_frequency_share=high_frequency_share(None, spectrum=spectrum),
      **ceiling(codec, frames, lpips),
    )
    rows.append(r)
    examples[name] = (frames[0], reconstruct(codec, frames[:1])[0])
    print(
      f"{name:9s} slope {r['spectral_slope']:6.2f}  HF share {r['high_frequency_share']:.4f}  "
      f"codec PSNR {r['psnr']:6.2f} dB  LPIPS {r['lpips']:.4f}  ({r['frames']} frames, {time.time() - t0:.0f} s)",
      flush=True,
    )
  if OUT.value:
    write_figure(OUT.value, examples, spectra)
    print(f"wrote {OUT.value}")
  print(json.dumps(dict(codec=CODEC.value, natural_image_slope=-2.0, sets=rows)))


if __name__ == "__main__":
  app.run(main)
