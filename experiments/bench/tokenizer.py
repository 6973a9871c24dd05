"""Encode / decode throughput of an HLQ codec (frames per second, median of repeats).

  python -m experiments.bench.tokenizer --codec runs/hlq_rgb/codec
  python -m experiments.bench.tokenizer --config experiments/configs/hlq_rgb.py   # random init

Prints one line per direction and a JSON summary. Also reports how often
encode(decode(c)) == c on the benchmark frames (random for a random init).
"""

from __future__ import annotations

import json
import time

from absl import flags

from experiments import cli

_CONFIG = cli.define_config("hlq_rgb")
_CODEC = flags.DEFINE_string("codec", None, "codec directory (default: random init of --config)")
_BATCH = flags.DEFINE_integer("batch", 8, "frames per call")
_SIZE = flags.DEFINE_integer("size", 128, "square frame size (multiple of the patch)")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed calls per direction (after a warm-up)")


def _time(fn, *args, repeats: int):
  import jax
  import numpy as np

  jax.block_until_ready(fn(*args))  # compile + warm-up
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return float(np.median(times))


def main(argv):
  del argv
  import jax
  import numpy as np

  from p3sim_jax.tokenizer import Codec, load_codec

  if _CODEC.value:
    codec = load_codec(_CODEC.value)
  else:
    from p3sim_jax.tokenizer.run_setup import hlq_config
    from p3sim_jax.tokenizer.train import init_model

    cfg = hlq_config(_CONFIG.value)
    codec = Codec(cfg, init_model(cfg, 0)[1])
  b, s = _BATCH.value, _SIZE.value
  rng = np.random.default_rng(0)
  scale = {"rgb": 1.0, "depth": 5.0, "flow": 4.0}[codec.modality]
  x = rng.random((b, s, s, codec.channels)) * scale + (0.5 if codec.modality == "depth" else 0)
  x = x.astype(np.float32)
  codes = codec.encode(x)
  t_enc = _time(codec.encode, x, repeats=_REPEATS.value)
  t_dec = _time(codec.decode, codes, repeats=_REPEATS.value)
  stable = float(np.mean(np.asarray(codec.encode(codec.decode(codes))) == np.asarray(codes)))
  out = {
    "codec": codec.identity,
    "device": str(jax.devices()[0].platform),
    "batch": b,
    "size": s,
    "encode_fps": b / t_enc,
    "decode_fps": b / t_dec,
    "encode_decode_code_stable": stable,
  }
  print(f"encode: {b / t_enc:8.1f} frames/s  ({s}x{s}, batch {b}, median of {_REPEATS.value})")
  print(f"decode: {b / t_dec:8.1f} frames/s")
  print(json.dumps(out))


if __name__ == "__main__":
  cli.run(main)
