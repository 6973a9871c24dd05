"""ArrayRecord shards of encoded images: the one-time packing step and the reader.

A record is b"P3I1", the name's length (uint32, little endian), the name (UTF-8) and the
encoded image (JPEG as packed, or the original file's bytes). Shards are
`images-00000-of-00008.array_record` beside an `index.json` with the record count, the
packing settings and the files that were skipped as unreadable. grain reads them through
`grain.sources.ArrayRecordDataSource` (random access, so a shuffled, sharded and resumable
order costs nothing).

  python -m experiments.pack_images --images /data/imagenet/train --out /data/imagenet_ar
"""

from __future__ import annotations

import glob
import io
import json
import logging
import os
import struct
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

MAGIC = b"P3I1"
INDEX = "index.json"
SUFFIX = ".array_record"


def encode_record(name: str, data: bytes) -> bytes:
  n = name.encode("utf-8")
  return MAGIC + struct.pack("<I", len(n)) + n + data


def decode_record(record: bytes) -> tuple[str, bytes]:
  if record[:4] != MAGIC:
    raise ValueError("not a p3sim image record (bad magic)")
  (n,) = struct.unpack("<I", record[4:8])
  return record[8 : 8 + n].decode("utf-8"), record[8 + n :]


def shard_paths(spec: str) -> list[str]:
  """ArrayRecord shards named by a directory that holds them, one file or a glob; [] if none."""
  if os.path.isdir(spec):
    return sorted(glob.glob(os.path.join(spec, "*" + SUFFIX)))
  if any(c in spec for c in "*?["):
    return sorted(p for p in glob.glob(spec) if p.endswith(SUFFIX))
  return [spec] if spec.endswith(SUFFIX) and os.path.isfile(spec) else []


def prepare_bytes(path: str, short_side: int, quality: int) -> bytes:
  """A file's bytes for a record: as they are, or (short_side > 0 and the image larger)
  resized so its shorter side is short_side and re-encoded as JPEG at `quality`. Raises on an
  unreadable or truncated image (it is fully decoded either way)."""
  from PIL import Image

  with open(path, "rb") as f:
    data = f.read()
  img = Image.open(io.BytesIO(data))
  w, h = img.size
  if short_side <= 0 or min(w, h) <= short_side:
    img.load()  # validates the whole file
    return data
  s = short_side / min(w, h)
  size = (max(1, round(w * s)), max(1, round(h * s)))
  img.draft("RGB", size)  # JPEG: decode at a reduced DCT scale >= size
  img = img.convert("RGB").resize(size, Image.BICUBIC, reducing_gap=None)
  out = io.BytesIO()
  img.save(out, format="JPEG", quality=quality)
  return out.getvalue()


def pack_images(
  paths: Sequence[str],
  out_dir: str,
  *,
  names: Sequence[str] | None = None,
  shards: int = 0,
  per_shard: int = 2048,
  short_side: int = 256,
  quality: int = 95,
  threads: int = 4,
) -> dict:
  """Write `paths` (in order) as ArrayRecord shards in out_dir; -> the index (also index.json).
  Unreadable files are named in a warning, skipped and listed in the index."""
  from array_record.python.array_record_module import ArrayRecordWriter

  if names is None:
    common = os.path.commonpath([os.path.abspath(p) for p in paths]) if len(paths) > 1 else ""
    names = [os.path.relpath(p, common) if common else os.path.basename(p) for p in paths]
  os.makedirs(out_dir, exist_ok=True)
  if shard_paths(out_dir):
    raise FileExistsError(f"{out_dir!r} already holds ArrayRecord shards; pack into an empty directory")
  n_shards = shards or max(1, -(-len(paths) // per_shard))
  bounds = [round(i * len(paths) / n_shards) for i in range(n_shards + 1)]
  skipped, records, files = [], 0, []

  def load(i):
    try:
      return prepare_bytes(paths[i], short_side, quality), None
    except Exception as e:  # noqa: BLE001 - any unreadable file is skipped, by name
      return None, f"{type(e).__name__}: {e}"

  with ThreadPoolExecutor(max(1, threads)) as pool:
    for s in range(n_shards):
      name = f"images-{s:05d}-of-{n_shards:05d}{SUFFIX}"
      writer = ArrayRecordWriter(os.path.join(out_dir, name), "group_size:1")
      for i, (data, err) in zip(range(bounds[s], bounds[s + 1]), pool.map(load, range(bounds[s], bounds[s + 1]))):
        if data is None:
          logging.warning("skipping unreadable image %s (%s)", paths[i], err)
          skipped.append({"path": paths[i], "error": err})
          continue
        writer.write(encode_record(names[i], data))
        records += 1
      writer.close()
      files.append(name)
  index = {
    "format": "p3sim-images-arrayrecord",
    "version": 1,
    "records": records,
    "shards": files,
    "short_side": short_side,
    "quality": quality,
    "skipped": skipped,
  }
  with open(os.path.join(out_dir, INDEX), "w") as f:
    json.dump(index, f, indent=1)
  logging.info("packed %d images into %d shards in %s (%d skipped)", records, n_shards, out_dir, len(skipped))
  return index
