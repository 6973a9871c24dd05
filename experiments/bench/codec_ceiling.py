"""An RGB codec's ceiling on a set of frames: PSNR and LPIPS of decode(encode(x)).

  python -m experiments.bench.codec_ceiling --codec runs/world/hlq_rgb/codec --clips runs/world/heldout_clips
  python -m experiments.bench.codec_ceiling --codec A/codec --codec B/codec --clips C1 --clips C2

No prediction can beat its codec on the pixels it is decoded to, so this is the ceiling of
every Psi score that passes through it. `--benchmark_out DIR` also writes decode(encode(target))
of every synthetic-benchmark item under --benchmark_data as a predictions folder, so that
`experiments.evaluate --predictions DIR` scores the codec's ceiling per case and per region
(covisible, disoccluded) exactly as it scores a predictor:

  python -m experiments.bench.codec_ceiling --codec runs/world/hlq_rgb/codec --clips runs/world/heldout_clips \
      --benchmark_data runs/world/eval_data --benchmark_out runs/world/codec_ceiling_predictions
  python -m experiments.evaluate --benchmark synthetic --data runs/world/eval_data \
      --predictions runs/world/codec_ceiling_predictions --out runs/world/eval_codec_ceiling With several codecs and clip folders, each codec is
scored on each folder (e.g. a codec trained on aliased renders and one trained on
anti-aliased renders, each on its own kind of frames). Prints a table; the last line is JSON.
"""

from __future__ import annotations

import json

import numpy as np
from absl import app, flags

CODECS = flags.DEFINE_multi_string("codec", [], "RGB codec directories (p3sim_jax.tokenizer.load_codec)")
CLIPS = flags.DEFINE_multi_string("clips", [], "clip folders to score on")
MAX_CLIPS = flags.DEFINE_integer("max_clips", 16, "clips per folder (sorted, the first N)")
FRAMES = flags.DEFINE_integer("frames", 4, "frames per clip (evenly spaced)")
BENCH_DATA = flags.DEFINE_string("benchmark_data", "", "a synthetic benchmark folder (ROOT/<case>/<clip>)")
BENCH_OUT = flags.DEFINE_string("benchmark_out", "", "write the first codec's reconstructions of its targets here")
BENCH_TARGETS = flags.DEFINE_list(
  "benchmark_targets", ["3", "-1"], "target frames (as evaluate's synthetic.target_frames)"
)


def write_benchmark_ceiling(codec, root: str, out: str, targets: list[int]) -> int:
  """decode(encode(target)) as PNGs at the synthetic benchmark's prediction paths."""
  import os

  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.codec_ceiling import reconstruct
  from p3sim_jax.eval.image_io import write_rgb

  n = 0
  for case in sorted(os.listdir(root)):
    for name in sorted(os.listdir(os.path.join(root, case))):
      cdir = os.path.join(root, case, name)
      if not os.path.isdir(cdir) or name.startswith("."):
        continue
      rgb = load_clip(cdir).rgb
      for t in targets:
        t1 = t % rgb.shape[0]
        rec = reconstruct(codec, rgb[t1][None].astype(np.float32))[0]
        path = os.path.join(out, case, name, f"{t1:03d}.png")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        write_rgb(path, rec)
        n += 1
  return n


def load_frames(folder: str) -> np.ndarray:
  from data_pipeline.clip_format import list_clips, load_clip

  out = []
  for path in list_clips(folder)[: MAX_CLIPS.value]:
    rgb = load_clip(path).rgb
    idx = np.linspace(0, len(rgb) - 1, FRAMES.value).round().astype(int)
    out.append(rgb[idx].astype(np.float32))
  if not out:
    raise ValueError(f"no clips in {folder!r}")
  return np.concatenate(out)


def main(argv):
  del argv
  from p3sim_jax.eval.codec_ceiling import ceiling
  from p3sim_jax.eval.lpips import LPIPS
  from p3sim_jax.tokenizer import load_codec

  if not CODECS.value or not CLIPS.value:
    raise app.UsageError("give at least one --codec and one --clips")
  lpips = LPIPS()
  frames = {c: load_frames(c) for c in CLIPS.value}
  rows = []
  for cdir in CODECS.value:
    codec = load_codec(cdir)
    for folder, x in frames.items():
      r = dict(codec=cdir, clips=folder, **ceiling(codec, x, lpips))
      rows.append(r)
      print(f"{cdir:48s} on {folder:40s} PSNR {r['psnr']:6.2f} dB  LPIPS {r['lpips']:.4f}  ({r['frames']} frames)")
  if BENCH_OUT.value:
    n = write_benchmark_ceiling(
      load_codec(CODECS.value[0]), BENCH_DATA.value, BENCH_OUT.value, [int(t) for t in BENCH_TARGETS.value]
    )
    print(f"wrote {n} codec reconstructions of benchmark targets to {BENCH_OUT.value}")
  print(json.dumps(dict(ceilings=rows)))


if __name__ == "__main__":
  app.run(main)
