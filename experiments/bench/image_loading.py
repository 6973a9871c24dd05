"""Image loading for the tokenizers: training crops per second from ArrayRecord shards.

  python -m experiments.bench.image_loading                       # photos made from bundled images
  python -m experiments.bench.image_loading --images /data/imagenet/train --count 2000

Without --images it writes --count ImageNet-like JPEGs (random crops of the photos that ship
with scikit-image and scikit-learn, resized to about 500x375, quality 90) to a temporary
folder. It packs them (experiments.pack_images' defaults: shorter side 256, JPEG 95) and reads
random resized crops of --size px through the grain stream the tokenizer trains on, with one
reading thread. It reports images per second of wall time and per CPU-second of the process
(the per-core figure; the stream's threads are all counted), the bare decode+crop rate, and
the same from the unpacked files. The last line is one JSON object.
"""

from __future__ import annotations

import json
import os
import tempfile
import time

from absl import flags

from experiments import cli

_IMAGES = flags.DEFINE_string("images", "", "an image folder or file list (default: made from bundled photos)")
_COUNT = flags.DEFINE_integer("count", 512, "images to make (without --images) or to use at most")
_SIZE = flags.DEFINE_integer("size", 128, "training crop size")
_SHORT_SIDE = flags.DEFINE_integer("short_side", 256, "packing: shorter side (0: keep the bytes)")
_READS = flags.DEFINE_integer("reads", 2000, "crops timed per measurement")
_THREADS = flags.DEFINE_integer("threads", 1, "grain reading threads")


def make_photos(out_dir: str, count: int, seed: int = 0) -> list[str]:
  """count JPEGs of about ImageNet's size cut from the bundled photos."""
  import numpy as np
  from PIL import Image

  from data_pipeline.images.sample_photos import sample_photos

  photos = list(sample_photos().values())
  if not photos:
    raise RuntimeError("no bundled photos (install scikit-image or scikit-learn), or pass --images")
  rng = np.random.default_rng(seed)
  paths = []
  for i in range(count):
    x = photos[i % len(photos)]
    h, w = x.shape[:2]
    ch, cw = int(h * rng.uniform(0.6, 1.0)), int(w * rng.uniform(0.6, 1.0))
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    img = Image.fromarray(x[y0 : y0 + ch, x0 : x0 + cw]).resize((500, 375), Image.BICUBIC)
    paths.append(os.path.join(out_dir, f"{i:06d}.JPEG"))
    img.save(paths[-1], quality=90)
  return paths


def _rate(fn, n: int) -> tuple[float, float]:
  fn(min(32, n))  # warm-up: threads, first reads
  w, c = time.perf_counter(), time.process_time()
  fn(n)
  return n / (time.perf_counter() - w), n / max(time.process_time() - c, 1e-9)


def main(argv):
  del argv
  import numpy as np

  from data_pipeline.images import ImageSource, list_images, pack_images
  from data_pipeline.images.source import decode_crop

  tmp = tempfile.mkdtemp(prefix="image_loading_")
  paths = list_images(_IMAGES.value)[: _COUNT.value] if _IMAGES.value else make_photos(tmp, _COUNT.value)
  t = time.perf_counter()
  index = pack_images(paths, os.path.join(tmp, "ar"), short_side=_SHORT_SIDE.value, threads=2)
  pack_s = time.perf_counter() - t
  size, reads = _SIZE.value, _READS.value
  out = {"images": len(paths), "size": size, "short_side": _SHORT_SIDE.value, "threads": _THREADS.value}
  out["pack_images_per_s"] = index["records"] / pack_s
  for kind, spec in (("arrayrecord", os.path.join(tmp, "ar")), ("files", None)):
    source = ImageSource(spec, heldout=0) if spec else None
    if source is None:
      list_path = os.path.join(tmp, "list.txt")
      with open(list_path, "w") as f:
        f.write("\n".join(paths))
      source = ImageSource(list_path, heldout=0)
    stream = source.train_stream(size, seed=0, threads=_THREADS.value, process_index=0, process_count=1)
    wall, cpu = _rate(lambda n, s=stream: [s.next_uint8() for _ in range(n)], reads)
    rng = np.random.default_rng(0)
    blobs = [source.reader[i][1] for i in range(min(len(source), 256))]
    _, bare = _rate(lambda n, b=blobs, r=rng: [decode_crop(b[i % len(b)], size, r) for i in range(n)], reads)
    out[kind] = {"images_per_s": wall, "images_per_cpu_s": cpu, "bare_decode_crop_per_cpu_s": bare}
    print(
      f"{kind:12s} {size}px crops: {wall:7.0f} images/s wall, {cpu:7.0f} per CPU-second "
      f"(bare decode+crop {bare:6.0f}/CPU-s)"
    )
  print(json.dumps(out))


if __name__ == "__main__":
  cli.run(main)
