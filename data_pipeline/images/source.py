"""A grain source of training crops from images: files or ArrayRecord shards.

  source = ImageSource("/data/imagenet/train")        # or a file list, or packed shards
  stream = source.train_stream(size=128, seed=0)       # random resized crops, this host's share
  batch = stream.sample(16)                            # {"x": (16, 128, 128, 3) float32 [0, 1], "mask"}
  state = stream.get_state(); stream.set_state(state)  # JSON-able: the exact place in the order
  x, mask = source.heldout(size=128)                   # centre crops of the held-out images

The images are split once by a seeded permutation into held-out (`heldout` of them) and
training images. The training order is grain's: this host's slice (process_index of
process_count) of the training images, shuffled per epoch by the seed, each image decoded and
cropped by a random resized crop (area fraction in `scale`, aspect ratio log-uniform in
`ratio`, then a horizontal flip by a coin) drawn from a generator that grain derives from the
seed and the example's index. So an example is a function of (seed, epoch, index), whatever
the thread count, and the iterator state restores the stream bit for bit.

Files that do not decode (corrupt, truncated, not an image) are named in a warning the first
time they are met, skipped (the stream moves on to the next example) and counted
(`stream.bad_files`, also part of the state).
"""

from __future__ import annotations

import io
import logging
import math
import os
import threading

import numpy as np

from data_pipeline.images.files import list_images
from data_pipeline.images.records import decode_record, shard_paths


class _FileReader:
  def __init__(self, paths):
    self.paths = list(paths)
    common = os.path.commonpath(self.paths) if len(self.paths) > 1 else os.path.dirname(self.paths[0])
    self.names = [os.path.relpath(p, common) for p in self.paths]

  def __len__(self):
    return len(self.paths)

  def __getitem__(self, i) -> tuple[str, bytes | None]:
    try:
      with open(self.paths[i], "rb") as f:
        return self.paths[i], f.read()
    except OSError:
      return self.paths[i], None


class _RecordReader:
  def __init__(self, shards):
    import grain

    self.shards = shards
    self.source = grain.sources.ArrayRecordDataSource(shards)

  def __len__(self):
    return len(self.source)

  def __getitem__(self, i) -> tuple[str, bytes | None]:
    try:
      return decode_record(self.source[int(i)])
    except ValueError:
      return f"record {int(i)} of {self.shards[0]}...", None


def _crop_box(w: int, h: int, rng: np.random.Generator, scale, ratio):
  """A random resized crop's box (x0, y0, cw, ch) in pixels (Inception-style; 10 tries, then
  the largest centred square)."""
  area = w * h
  for _ in range(10):
    target = area * rng.uniform(scale[0], scale[1])
    ar = math.exp(rng.uniform(math.log(ratio[0]), math.log(ratio[1])))
    cw, ch = int(round(math.sqrt(target * ar))), int(round(math.sqrt(target / ar)))
    if 0 < cw <= w and 0 < ch <= h:
      return int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1)), cw, ch
  c = min(w, h)
  return (w - c) // 2, (h - c) // 2, c, c


_REDUCED = {1: None, 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}


def _decode_cv2(data: bytes, fmt: str, reduce: int):
  """OpenCV's decode (faster than PIL's), RGB, at 1/reduce of the size (JPEG), or None where it
  cannot vouch for the file: a JPEG without its end marker (OpenCV would return the truncated
  image), a format it does not read. The caller falls back to PIL, which raises on bad data."""
  import cv2

  if fmt == "JPEG" and data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
    return None
  flag = getattr(cv2, _REDUCED[reduce]) if reduce > 1 else cv2.IMREAD_COLOR
  x = cv2.imdecode(np.frombuffer(data, np.uint8), flag | cv2.IMREAD_IGNORE_ORIENTATION)
  return None if x is None else x


def decode_crop(data: bytes, size: int, rng: np.random.Generator | None, scale=(0.25, 1.0), ratio=(3 / 4, 4 / 3)):
  """-> (size, size, 3) uint8: a random resized crop (rng given; with a flip by a coin) or the
  largest centred square (rng None). JPEGs are decoded (OpenCV) at the smallest DCT scale
  (1/2, 1/4, 1/8) that keeps the crop at >= size pixels, so the remaining resize is below 2x
  and bilinear (area averaging beyond 2x). Raises on a corrupt or truncated file."""
  import cv2
  from PIL import Image

  img = Image.open(io.BytesIO(data))  # reads the header only: size and format
  w, h = img.size
  if rng is None:
    c = min(w, h)
    x0, y0, cw, ch = (w - c) // 2, (h - c) // 2, c, c
  else:
    x0, y0, cw, ch = _crop_box(w, h, rng, scale, ratio)
  reduce = 1
  if img.format == "JPEG":
    while reduce < 8 and min(cw, ch) / (2 * reduce) >= size:
      reduce *= 2
  x = _decode_cv2(data, img.format, reduce) if img.format in ("JPEG", "PNG", "WEBP", "BMP") else None
  if x is None:  # PIL: raises on truncated or corrupt data
    x, reduce = np.asarray(img.convert("RGB"))[..., ::-1], 1
  ry, rx = x.shape[0] / h, x.shape[1] / w
  y1, y2 = int(round(y0 * ry)), max(int(round((y0 + ch) * ry)), int(round(y0 * ry)) + 1)
  x1, x2 = int(round(x0 * rx)), max(int(round((x0 + cw) * rx)), int(round(x0 * rx)) + 1)
  crop = x[y1:y2, x1:x2]
  # bilinear below 2x (a JPEG's DCT scale leaves at most that), area averaging above (antialiased)
  far = min(crop.shape[:2]) >= 2 * size
  out = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if far else cv2.INTER_LINEAR)
  out = out[:, ::-1] if rng is not None and rng.random() < 0.5 else out
  return np.ascontiguousarray(out[..., ::-1])  # BGR -> RGB


class ImageSource:
  """Images named by `spec`: a directory (ImageNet's train/<wnid>/*.JPEG, or flat), a file
  list, or ArrayRecord shards (a directory of them, a file or a glob; see records.py).
  `heldout` images (at most an eighth of them; of fewer than 16, all but one) are set aside
  by a seeded permutation."""

  def __init__(self, spec: str, heldout: int = 0, seed: int = 0):
    shards = shard_paths(spec)
    self.kind = "arrayrecord" if shards else "files"
    self.reader = _RecordReader(shards) if shards else _FileReader(list_images(spec))
    n = len(self.reader)
    if n < 1:
      raise ValueError(f"image source {spec!r} holds no images")
    heldout = min(int(heldout), n // 8 if n >= 16 else n - 1)  # at most an eighth (small sets: all but one)
    order = np.random.default_rng([seed, 0x1A6E]).permutation(n)
    self.heldout_index, self.train_index = np.sort(order[:heldout]), np.sort(order[heldout:])
    self.spec = spec

  def __len__(self):
    return len(self.reader)

  def heldout(self, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Centre crops of the held-out images (bad files skipped, by name): (x, mask) float32."""
    xs = []
    for i in self.heldout_index:
      name, data = self.reader[int(i)]
      try:
        xs.append(decode_crop(data, size, None))
      except Exception as e:  # noqa: BLE001
        logging.warning("skipping unreadable held-out image %s (%s: %s)", name, type(e).__name__, e)
    if not xs:
      raise ValueError(f"no readable held-out image in {self.spec!r}")
    x = np.stack(xs).astype(np.float32) / 255.0
    return x, np.ones(x.shape[:3] + (1,), np.float32)

  def train_stream(
    self,
    size: int,
    seed: int,
    *,
    scale=(0.25, 1.0),
    ratio=(3 / 4, 4 / 3),
    threads: int = 2,
    prefetch: int = 64,
    process_index: int | None = None,
    process_count: int | None = None,
  ) -> ImageStream:
    return ImageStream(self, size, seed, scale, ratio, threads, prefetch, process_index, process_count)


class ImageStream:
  """This host's endless, resumable stream of training crops (see the module docstring)."""

  def __init__(self, source, size, seed, scale, ratio, threads, prefetch, process_index, process_count):
    import grain

    if process_index is None or process_count is None:
      import jax

      process_index, process_count = jax.process_index(), jax.process_count()
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index {process_index} is not in [0, {process_count})")
    index = source.train_index[process_index::process_count]
    if len(index) == 0:
      raise ValueError(f"no training images for host {process_index} of {process_count}")
    self.source, self.size, self.scale, self.ratio = source, int(size), tuple(scale), tuple(ratio)
    self.bad_files: set[str] = set()
    self._lock = threading.Lock()
    reader = source.reader
    ds = (
      grain.MapDataset.source(index.tolist())
      .shuffle(seed=seed)
      .repeat()
      .map(lambda i: reader[i])
      .random_map(self._decode, seed=seed + 1)
    )
    self._dataset = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, threads), prefetch_buffer_size=prefetch))
    self._iter = iter(self._dataset)

  def _decode(self, item, rng):
    name, data = item
    try:
      if data is None:
        raise OSError("cannot be read")
      return decode_crop(data, self.size, rng, self.scale, self.ratio)
    except Exception as e:  # noqa: BLE001 - any undecodable file is skipped, by name
      with self._lock:
        new = name not in self.bad_files
        self.bad_files.add(name)
      if new:
        logging.warning("skipping unreadable image %s (%s: %s)", name, type(e).__name__, e)
      return None  # grain drops it; the stream goes on with the next example

  def next_uint8(self) -> np.ndarray:
    return next(self._iter)

  def sample(self, batch_size: int) -> dict[str, np.ndarray]:
    x = np.stack([next(self._iter) for _ in range(batch_size)]).astype(np.float32) / 255.0
    return {"x": x, "mask": np.ones(x.shape[:3] + (1,), np.float32)}

  def get_state(self) -> dict:
    return {"iterator": self._iter.get_state(), "bad_files": sorted(self.bad_files)}

  def set_state(self, state: dict) -> None:
    self._iter.set_state(state["iterator"])
    self.bad_files = set(state.get("bad_files", ()))
