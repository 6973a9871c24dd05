"""A data source over per-length loaders, for the sequence-length curriculum.

`make_loader(length)` builds an iterator of global batch dicts with get_state() (bytes or
str of JSON, or a dict) and set_state(); e.g. data_pipeline.loader.make_train_loader with
`length=`. Its iterator state is "the next global step", so when the curriculum switches
length at train step s the new loader starts at step s of its stream: the data keeps going
forward instead of replaying the stream's start. The saved state names the active length
and that loader's state, so a resume in either phase continues exactly.
(p3sim_jax never imports data_pipeline; experiments.pretrain passes the factory in.)
"""

from __future__ import annotations

import json
from collections.abc import Callable


def _as_dict(state) -> dict:
  if isinstance(state, (bytes, str)):
    return json.loads(state)
  return dict(state)


class CurriculumSource:
  def __init__(self, make_loader: Callable[[int], object], *, vocab_size: int, num_token_types: int, type_names):
    self._make = make_loader
    self.vocab_size, self.num_token_types = int(vocab_size), int(num_token_types)
    self.type_names = tuple(type_names)
    self.length = None
    self.loader = None
    self.steps_done = 0  # global train steps drawn so far

  def _switch(self, length: int, state: dict | None = None):
    if self.loader is not None and hasattr(self.loader, "close"):
      self.loader.close()
    self.loader, self.length = self._make(length), length
    if state is None:  # continue the stream at this step
      state = _as_dict(self.loader.get_state())
      state["next_step"] = self.steps_done
    self.loader.set_state(json.dumps(state, sort_keys=True).encode())

  def next_batch(self, seq_len: int) -> dict:
    if seq_len != self.length:
      self._switch(seq_len)
    batch = next(self.loader)
    self.steps_done += 1
    return batch

  def get_state(self) -> dict:
    loader = None if self.loader is None else _as_dict(self.loader.get_state())
    return {"length": self.length, "steps_done": self.steps_done, "loader": loader}

  def set_state(self, state: dict) -> None:
    self.steps_done = int(state["steps_done"])
    if state.get("length") is not None:
      self._switch(int(state["length"]), state["loader"])

  def start_prefetch(self) -> None:
    if self.loader is not None and hasattr(self.loader, "start_prefetch"):
      self.loader.start_prefetch()

  def close(self) -> None:
    if self.loader is not None and hasattr(self.loader, "close"):
      self.loader.close()
