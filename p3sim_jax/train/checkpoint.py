"""orbax CheckpointManager: async, keep-N, atomic (orbax writes to a temporary directory
and renames it when every process has finished), with the train state and the data
iterator state saved together at the same step.

The data iterator state (source.get_state(): a JSON-able dict) goes through grain's orbax
handler, which writes one file per process (process_<i>-of-<n>.json): each host iterates
over its own rows of the global batch.

Never lost: `keep` counts the newest checkpoints kept (>= 1; 0 keeps every one), so the
latest is never deleted. `restore_latest` falls back to the newest checkpoint that reads:
one that does not is moved aside to `<directory>.unreadable/<step>` (kept for a post-mortem,
and so a later save of that step is not skipped as present) and the skip is logged.
"""

from __future__ import annotations

import json
import logging
import os
import time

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


def check_keep(keep) -> int:
  """checkpoint.keep: the newest N checkpoints are kept; 0 keeps all of them."""
  if isinstance(keep, bool) or not isinstance(keep, int) or keep < 0:
    raise ValueError(
      f"checkpoint.keep must be an integer >= 1 (newest kept), or 0 to keep every checkpoint; got {keep!r}"
    )
  return keep


class Checkpointer:
  def __init__(self, directory: str, *, keep: int = 3, every: int = 1000, async_save: bool = True):
    directory = directory if "://" in directory else os.path.abspath(directory)
    self.every = int(every)
    keep = check_keep(keep)
    options = ocp.CheckpointManagerOptions(
      max_to_keep=keep or None, save_interval_steps=1, enable_async_checkpointing=async_save, create=True
    )
    self.manager = ocp.CheckpointManager(directory, options=options)
    self.directory = directory

  @classmethod
  def in_workdir(cls, workdir: str, checkpoint_cfg) -> Checkpointer:
    """The checkpointer of a training workdir (WORKDIR/checkpoints), from a config's
    `checkpoint` block (keep, every, async_save): Psi's and the tokenizers' alike."""
    return cls(
      os.path.join(workdir, "checkpoints"),
      keep=checkpoint_cfg.keep,
      every=checkpoint_cfg.every,
      async_save=checkpoint_cfg.async_save,
    )

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def restore_or_init(self, setup, source, seed: int, *, primary: bool = True) -> tuple[int, object]:
    """(start step, train state): the newest checkpoint that restores (`source` set to its
    saved iterator state), else step 0 and `setup.init_state(seed)`."""
    restored = self.restore_latest(setup.abstract_state(), source, primary=primary) if self.latest_step() else None
    if restored:
      logging.info("resumed from step %d (%s)", restored[0], self.directory)
      return restored
    return 0, setup.init_state(int(seed))

  def due(self, step: int) -> bool:
    """Whether save(step) (not forced) writes a checkpoint."""
    return self.every > 0 and step % self.every == 0

  def save(self, step: int, state, source, *, force: bool = False) -> bool:
    if not force and not self.due(step):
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

  def restore_latest(self, abstract_state, source, *, primary: bool = True) -> tuple[int, object] | None:
    """(step, state) of the newest checkpoint that restores, or None if there is none.

    A checkpoint that fails to restore is logged with the reason and moved aside (by
    process 0), and the next older one is tried; all failing is an error listing each."""
    skipped = []
    for step in sorted(self.manager.all_steps(), reverse=True):
      try:
        return step, self.restore(step, abstract_state, source)
      except Exception as e:  # orbax/tensorstore raise many types for a damaged directory
        reason = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
        logging.warning(
          "checkpoint step %d in %s does not restore (%s); trying an older one", step, self.directory, reason
        )
        skipped.append((step, reason))
        if primary:
          self._move_aside(step)
    if skipped:
      raise RuntimeError(
        f"no checkpoint in {self.directory} restores (moved aside to {self.directory}.unreadable/): "
        + "; ".join(f"step {s}: {r}" for s, r in skipped)
      )
    return None

  def _move_aside(self, step: int) -> None:
    from etils import epath

    src = epath.Path(self.directory) / str(step)
    dst_dir = epath.Path(self.directory + ".unreadable")
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"
    try:
      src.rename(dst)
      logging.warning("moved unreadable checkpoint %s to %s", src, dst)
    except Exception as e:  # rename is not atomic on every object store; never fatal
      logging.warning("could not move unreadable checkpoint %s aside: %s", src, e)
    self.manager.reload()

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
