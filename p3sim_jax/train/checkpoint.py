"""orbax CheckpointManager: async, keep-N, atomic (orbax writes to a temporary directory
and renames it when every process has finished), with the train state and the data
iterator state saved together at the same step.

The data iterator state is a JSON-able dict (SyntheticTokenSource.get_state(), or a grain
iterator's get_state()); it is saved per process (`data_p{index}`) because each host
iterates over its own shard of the data.
"""
from __future__ import annotations

import logging
import os

import jax
import orbax.checkpoint as ocp


def _data_item() -> str:
  return f"data_p{jax.process_index()}"


class Checkpointer:
  def __init__(self, directory: str, *, keep: int = 3, every: int = 1000, async_save: bool = True):
    directory = directory if "://" in directory else os.path.abspath(directory)
    self.every = int(every)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, save_interval_steps=1, enable_async_checkpointing=async_save,
        create=True)
    self.manager = ocp.CheckpointManager(directory, options=options)
    self.directory = directory

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state, data_state: dict, *, force: bool = False) -> bool:
    if not force and (self.every <= 0 or step % self.every):
      return False
    if step in self.manager.all_steps():
      return False
    args = {"state": ocp.args.StandardSave(state), _data_item(): ocp.args.JsonSave(data_state)}
    saved = self.manager.save(step, args=ocp.args.Composite(**args), force=True)
    if saved:
      logging.info("checkpoint: saving step %d to %s (async)", step, self.directory)
    return saved

  def restore(self, step: int, abstract_state):
    args = {"state": ocp.args.StandardRestore(abstract_state), _data_item(): ocp.args.JsonRestore()}
    out = self.manager.restore(step, args=ocp.args.Composite(**args))
    return out["state"], out[_data_item()]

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
