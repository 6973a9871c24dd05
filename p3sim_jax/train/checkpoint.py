"""orbax CheckpointManager: async, keep-N, atomic (orbax writes to a temporary directory
and renames it when every process has finished), with the train state and the data
iterator state saved together at the same step.

The data iterator state (source.get_state(): a JSON-able dict) goes through grain's orbax
handler, which writes one file per process (process_<i>-of-<n>.json): each host iterates
over its own rows of the global batch.
"""

from __future__ import annotations

import json
import logging
import os

import grain
import orbax.checkpoint as ocp


class _DataStateItem:
  """What grain's CheckpointHandler expects (bytes state) in front of a dict-state source."""

  def __init__(self, source, snapshot: dict | None = None):
    # Saving snapshots the state now: an async save may serialise it after the loop has
    # drawn more batches.
    self.source, self.snapshot = source, snapshot

  def get_state(self) -> bytes:
    state = self.snapshot if self.snapshot is not None else self.source.get_state()
    return json.dumps(state, sort_keys=True).encode()

  def set_state(self, state: bytes) -> None:
    self.source.set_state(json.loads(state))

  def start_prefetch(self) -> None:
    if hasattr(self.source, "start_prefetch"):
      self.source.start_prefetch()


class Checkpointer:
  def __init__(self, directory: str, *, keep: int = 3, every: int = 1000, async_save: bool = True):
    directory = directory if "://" in directory else os.path.abspath(directory)
    self.every = int(every)
    options = ocp.CheckpointManagerOptions(
      max_to_keep=keep, save_interval_steps=1, enable_async_checkpointing=async_save, create=True
    )
    self.manager = ocp.CheckpointManager(directory, options=options)
    self.directory = directory

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, source, *, force: bool = False) -> bool:
    if not force and (self.every <= 0 or step % self.every):
      return False
    if step in self.manager.all_steps():
      return False
    args = {
      "state": ocp.args.StandardSave(state),
      "data": grain.checkpoint.CheckpointSave(_DataStateItem(source, snapshot=source.get_state())),
    }
    saved = self.manager.save(step, args=ocp.args.Composite(**args), force=True)
    if saved:
      logging.info("checkpoint: saving step %d to %s (async)", step, self.directory)
    return saved

  def restore(self, step: int, abstract_state, source):
    """The train state at `step`; `source` is set to its saved iterator state in place."""
    args = {
      "state": ocp.args.StandardRestore(abstract_state),
      "data": grain.checkpoint.CheckpointRestore(_DataStateItem(source)),
    }
    out = self.manager.restore(step, args=ocp.args.Composite(**args))
    return out["state"]

  def reached_preemption(self, step: int) -> bool:
    try:
      return bool(self.manager.reached_preemption(step))
    except Exception:
      return False

  def wait(self):
    self.manager.wait_until_finished()

  def close(self):
    self.manager.wait_until_finished()
    self.manager.close()
