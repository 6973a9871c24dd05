"""Pack an image dataset into ArrayRecord shards once, for fast random-access reading.

  python -m experiments.pack_images --images /data/imagenet/train --out /data/imagenet_ar
  python -m experiments.pack_images --images openimages_train.txt --out /data/oi_ar --short_side=0

--images is a directory (ImageNet's train/<wnid>/*.JPEG, or a flat folder) or a file list
(data_pipeline/images/files.py). Each image is stored resized so that its shorter side is
--short_side (JPEG at --quality; 0 keeps the files' own bytes), which makes decoding a
training crop several times cheaper. Unreadable files are named, skipped and listed in
OUT/index.json. Train on the result with --config.data.images=OUT.
"""

from __future__ import annotations

import json

from absl import flags

from experiments import cli

_IMAGES = flags.DEFINE_string("images", None, "a directory of images or a file list", required=True)
_OUT = flags.DEFINE_string("out", None, "output directory (must not hold shards yet)", required=True)
_SHARDS = flags.DEFINE_integer("shards", 0, "number of shards (0: one per --per_shard images)")
_PER_SHARD = flags.DEFINE_integer("per_shard", 2048, "images per shard when --shards is 0")
_SHORT_SIDE = flags.DEFINE_integer("short_side", 256, "resize so the shorter side is this (0: keep the bytes)")
_QUALITY = flags.DEFINE_integer("quality", 95, "JPEG quality of resized images")
_THREADS = flags.DEFINE_integer("threads", 4, "decode/encode threads")


def main(argv):
  del argv
  from data_pipeline.images import list_images, pack_images

  paths = list_images(_IMAGES.value)
  index = pack_images(
    paths,
    _OUT.value,
    shards=_SHARDS.value,
    per_shard=_PER_SHARD.value,
    short_side=_SHORT_SIDE.value,
    quality=_QUALITY.value,
    threads=_THREADS.value,
  )
  print(json.dumps({k: v for k, v in index.items() if k != "skipped"} | {"skipped": len(index["skipped"])}))


if __name__ == "__main__":
  cli.run(main)
