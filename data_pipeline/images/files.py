"""Image files in the usual dataset layouts, listed in a fixed order.

`list_images(spec)` accepts
  - a directory: every image file below it, recursively. This covers ImageNet's
    `train/<wnid>/*.JPEG` (give the `train` directory) and a flat folder alike;
  - a file list (`.txt`, `.lst`, `.csv`): one path per line (the first comma-separated field
    of a `.csv`, whose header line is skipped if it names no file), relative to the list's
    own directory unless absolute; blank lines and lines starting with '#' are skipped.
A directory is listed sorted (by relative path), a file list in its own order, so every host
sees the same sequence.
"""

from __future__ import annotations

import os

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".ppm", ".tif", ".tiff")
LIST_EXTENSIONS = (".txt", ".lst", ".csv")


def is_image_name(name: str) -> bool:
  return name.lower().endswith(IMAGE_EXTENSIONS)


def list_images(spec: str) -> list[str]:
  """-> absolute paths of the images `spec` names (a directory or a file list), sorted."""
  if not spec:
    raise ValueError("no image source given (a directory, a file list or ArrayRecord shards)")
  if os.path.isdir(spec):
    root = os.path.abspath(spec)
    rel = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
      dirnames.sort()
      rel += [os.path.relpath(os.path.join(dirpath, f), root) for f in filenames if is_image_name(f)]
    paths = [os.path.join(root, r) for r in sorted(rel)]
    if not paths:
      raise ValueError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) under {spec!r}")
    return paths
  if os.path.isfile(spec) and spec.lower().endswith(LIST_EXTENSIONS):
    base = os.path.dirname(os.path.abspath(spec))
    paths = []
    with open(spec) as f:
      for i, line in enumerate(f):
        line = line.strip()
        if spec.lower().endswith(".csv"):
          line = line.split(",")[0].strip()
          if i == 0 and not is_image_name(line):
            continue  # a header
        if not line or line.startswith("#"):
          continue
        paths.append(os.path.normpath(line if os.path.isabs(line) else os.path.join(base, line)))
    if not paths:
      raise ValueError(f"file list {spec!r} names no images")
    return paths
  raise ValueError(f"image source {spec!r} is neither a directory nor a file list ({', '.join(LIST_EXTENSIONS)})")
