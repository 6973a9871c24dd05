"""Write a directory all at once: readers see the old one or the complete new one, never
a half-written one (clips, codecs; orbax handles checkpoints itself).

    with atomic_directory("runs/x/codec") as tmp:
        np.savez(os.path.join(tmp, "params.npz"), ...)

The files go into a hidden sibling; on success it is renamed into place (an existing
directory is first moved aside and removed after), on any exception it is deleted.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator


@contextlib.contextmanager
def atomic_directory(path: str) -> Iterator[str]:
  path = os.path.abspath(path)
  parent, name = os.path.split(path)
  os.makedirs(parent, exist_ok=True)
  tmp = tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent)
  try:
    yield tmp
    old = None
    if os.path.exists(path):
      old = tempfile.mkdtemp(prefix=f".{name}.old-", dir=parent)
      os.rename(path, os.path.join(old, name))
    os.rename(tmp, path)
    if old is not None:
      shutil.rmtree(old, ignore_errors=True)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
