"""One run per workdir: an exclusive OS file lock on WORKDIR/.lock, held while training.

The lock is `fcntl.flock` on an open file, so the kernel drops it when the process dies,
kill -9 included: a crashed run never leaves a stale lock behind (the file stays; only
the lock on it matters). The file records who holds it, for the second run's message.

Multi-process runs (one process per host) take it on process 0 only, and every process
learns the outcome, so that all of them stop together.

A gs:// (or other object-store) workdir cannot be locked this way: object stores have no
advisory locks. There the guard is the launcher (experiments.launch_pod starts one command
per pod; a second pod on the same workdir is the operator's mistake) and orbax, which
writes each checkpoint to a temporary name and commits it by a rename; the run logs a
warning that the workdir is not locked.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time

import jax
import numpy as np


class WorkdirLockedError(RuntimeError):
  """Another live run holds this workdir."""


class WorkdirLock:
  def __init__(self, workdir: str):
    self.workdir = workdir
    self.path = None if "://" in workdir else os.path.join(os.path.abspath(workdir), ".lock")
    self._file = None

  def acquire(self) -> WorkdirLock:
    """Take the lock (process 0) or raise WorkdirLockedError on every process."""
    problem = None
    if jax.process_index() == 0:
      if self.path is None:
        logging.warning(
          "workdir %s is on an object store and is not locked: make sure only one run uses it", self.workdir
        )
      else:
        problem = self._try_lock()
    if jax.process_count() > 1:
      from jax.experimental import multihost_utils

      failed = multihost_utils.process_allgather(np.asarray(problem is not None)).any()
      if failed and problem is None:
        problem = f"workdir {self.workdir} is in use by another run (process 0 could not lock it)"
    if problem:
      raise WorkdirLockedError(problem)
    return self

  def _try_lock(self) -> str | None:
    os.makedirs(os.path.dirname(self.path), exist_ok=True)
    f = open(self.path, "a+")  # noqa: SIM115 (held open for the run: the lock lives on this descriptor)
    try:
      fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      f.seek(0)
      holder = _describe(f.read())
      f.close()
      return (
        f"workdir {self.workdir} is in use by another run ({holder}); "
        f"wait for it to finish, stop it, or pick another --workdir"
      )
    f.seek(0)
    f.truncate()
    f.write(
      json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%FT%TZ", time.gmtime())})
    )
    f.flush()
    self._file = f
    return None

  def release(self) -> None:
    if self._file is not None:
      fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
      self._file.close()
      self._file = None

  def __enter__(self):
    return self.acquire()

  def __exit__(self, *exc):
    self.release()


def _describe(record: str) -> str:
  try:
    h = json.loads(record)
    return f"pid {h['pid']} on host {h['host']}, since {h['since']}"
  except (ValueError, KeyError, TypeError):
    return "holder unknown"
