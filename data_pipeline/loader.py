"""The grain loader: token store -> training sequences -> global jax.Array batches.

    loader = make_train_loader(config, mesh, batch_sharding)
    batch = next(loader)            # {"tokens", "positions", "modality", "loss_weights"}: global jax.Arrays
    # checkpoint it with the train state (grain's orbax handler):
    mngr.save(step, args=ocp.args.Composite(state=..., data=grain.checkpoint.CheckpointSave(loader)))
    mngr.restore(step, args=ocp.args.Composite(state=..., data=grain.checkpoint.CheckpointRestore(loader)))

Pipeline (grain MapDataset, random access all the way, so the position is the state):
  clip positions -> shuffle(seed) per epoch -> repeat -> map_with_index(SequenceBuilder)
  -> this process's rows of every global batch -> batch -> [start:] -> worker processes.
Global example j of step s is example s * global_batch + j whatever the host or worker
count. Each process reads exactly the rows of the global batch its devices hold (from
the batch sharding), so no example is read by two hosts unless the sharding replicates
rows across hosts. The iterator state is the next global step plus the fingerprint of
what defines the stream; a restore rebuilds the pipeline at that step, so the batches
after a resume are those an uninterrupted run would have seen (and a state saved with N
workers restores under any worker count).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from typing import Any

import grain
import numpy as np

from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.token_store import TokenStore
from data_pipeline.training_sequences import SequenceBuilder

log = logging.getLogger(__name__)
STATE_VERSION = 1


class _BatchRows(grain.MapDataset):
  """Element i = parent[(i // n) * global_batch + rows[i % n]]: this host's rows of each batch."""

  def __init__(self, parent: grain.MapDataset, global_batch: int, rows: Sequence[int]):
    super().__init__(parent)
    self._global_batch, self._rows = int(global_batch), tuple(int(r) for r in rows)

  def __len__(self) -> int:
    return (len(self._parent) // self._global_batch) * len(self._rows)

  def __getitem__(self, index):
    if isinstance(index, slice):
      return self.slice(index)
    step, j = divmod(int(index), len(self._rows))
    return self._parent[step * self._global_batch + self._rows[j]]

  def __str__(self) -> str:
    return f"_BatchRows(global_batch={self._global_batch}, rows={len(self._rows)})"


def example_dataset(
  config: Any, *, length: int | None = None, store: TokenStore | None = None, with_index: bool = False
) -> tuple[grain.MapDataset, SequenceBuilder]:
  """Global examples as a grain MapDataset: element i is example i (epoch i // N)."""
  d = config.data
  store = store or TokenStore(d.store)
  recipe = SequenceRecipe.from_config(config, length=length)
  builder = SequenceBuilder(store, recipe, d.seed, with_index=with_index)
  n = len(builder.usable_clips)
  if n == 0:
    raise ValueError(f"token store {d.store}: no clip fits any mode (frames {sorted(set(store.frames))})")
  if n < len(store):
    log.warning(
      "%d of %d clips fit no mode (too few frames or missing modalities) and are left out", len(store) - n, len(store)
    )
  ds = (
    grain.MapDataset.source(range(n))
    .shuffle(seed=int(d.seed) % (1 << 32))  # a fresh permutation each epoch
    .repeat(None if not d.num_epochs else int(d.num_epochs))
    .map_with_index(builder)
  )
  return ds, builder


def die_with_parent(worker_index: int = 0, worker_count: int = 0) -> None:
  """grain worker set-up: the kernel kills this worker when its parent dies (kill -9 of the
  trainer included), so no orphaned worker (nor multiprocessing's resource tracker, which
  exits once every process holding it has) outlives the run. Linux only; elsewhere a no-op."""
  import ctypes
  import os
  import signal
  import sys

  if not sys.platform.startswith("linux"):
    return
  pr_set_pdeathsig = 1
  parent = os.getppid()
  ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
  if os.getppid() != parent:  # the parent died before the call above
    os._exit(1)


def process_rows(batch_sharding, global_batch: int, length: int) -> list[int]:
  """Rows of the (global_batch, length) array that this process's devices hold, in order."""
  idx = batch_sharding.addressable_devices_indices_map((global_batch, length))
  spans = set()
  for sl in idx.values():
    s = sl[0] if sl else slice(None)
    start, stop, _ = s.indices(global_batch)
    spans.add((start, stop))
  rows: list[int] = []
  for start, stop in sorted(spans):
    rows.extend(r for r in range(start, stop) if not rows or r > rows[-1])
  return rows


def _leaf_sharding(batch_sharding, ndim: int):
  from jax.sharding import NamedSharding, PartitionSpec

  spec = tuple(batch_sharding.spec) + (None,) * 8
  return NamedSharding(batch_sharding.mesh, PartitionSpec(*spec[:ndim]))


class GlobalBatchIterator(Iterator[dict]):
  """Yields global jax.Array batch dicts; get_state/set_state make it an orbax-checkpointable item."""

  def __init__(
    self,
    config: Any,
    batch_sharding,
    *,
    length: int | None = None,
    with_index: bool = False,
    store: TokenStore | None = None,
  ):
    d = config.data
    self.global_batch = int(d.global_batch)
    self.length = int(length or config.sequence.length)
    self.batch_sharding = batch_sharding
    self.worker_count, self.buffer, self.threads = int(d.worker_count), int(d.worker_buffer_size), int(d.read_threads)
    self.examples, self.builder = example_dataset(config, length=self.length, store=store, with_index=with_index)
    try:
      batch_sharding.shard_shape((self.global_batch, self.length))
    except ValueError as e:
      raise ValueError(
        f"global batch {self.global_batch} does not split over the batch sharding "
        f"{batch_sharding.spec} of mesh {dict(batch_sharding.mesh.shape)}: {e}"
      ) from e
    self.rows = process_rows(batch_sharding, self.global_batch, self.length)
    if not self.rows:
      raise ValueError("this process holds no rows of the batch sharding")
    self.local = _BatchRows(self.examples, self.global_batch, self.rows).batch(len(self.rows), drop_remainder=True)
    self.fingerprint = {
      "store": str(d.store),
      "seed": int(d.seed),
      "global_batch": self.global_batch,
      "length": self.length,
      "num_epochs": int(d.num_epochs or 0),
      "clips": len(self.builder.usable_clips),
      "modes": {k: round(v, 6) for k, v in self.builder.recipe.mode_probs.items()},
    }
    self.step = 0  # next global step this iterator yields
    self._it = None
    self._shardings = {}

  # -- iteration --------------------------------------------------------------------------
  def _start(self):
    ds = self.local[self.step :].to_iter_dataset(
      grain.ReadOptions(num_threads=self.threads, prefetch_buffer_size=max(1, self.buffer))
    )
    if self.worker_count > 0:
      ds = ds.mp_prefetch(
        grain.MultiprocessingOptions(num_workers=self.worker_count, per_worker_buffer_size=self.buffer),
        worker_init_fn=die_with_parent,
      )
    self._it = iter(ds)

  def next_local(self) -> dict[str, np.ndarray]:
    """This process's rows of the next global batch, as NumPy (advances the state)."""
    if self._it is None:
      self._start()
    local = next(self._it)
    self.step += 1
    return local

  def __next__(self) -> dict:
    import jax

    local = self.next_local()
    out = {}
    for k, v in local.items():
      v = np.asarray(v)
      sh = self._shardings.get((k, v.ndim))
      if sh is None:
        sh = self._shardings[(k, v.ndim)] = _leaf_sharding(self.batch_sharding, v.ndim)
      out[k] = jax.make_array_from_process_local_data(sh, v, (self.global_batch,) + v.shape[1:])
    return out

  def __iter__(self):
    return self

  # -- checkpointing (grain.checkpoint.CheckpointSave / CheckpointRestore call these) -------
  def get_state(self) -> bytes:
    return json.dumps({"version": STATE_VERSION, "next_step": self.step, **self.fingerprint}, sort_keys=True).encode()

  def set_state(self, state: bytes | str | dict) -> None:
    if isinstance(state, (bytes, str)):
      state = json.loads(state)
    if state.get("version") != STATE_VERSION:
      raise ValueError(f"loader state version {state.get('version')} != {STATE_VERSION}")
    diffs = [f"{k}: checkpoint {state.get(k)!r}, now {v!r}" for k, v in self.fingerprint.items() if state.get(k) != v]
    if diffs:
      raise ValueError("the checkpointed data stream differs from this loader's: " + "; ".join(diffs))
    self.close()
    self.step = int(state["next_step"])

  def start_prefetch(self) -> None:
    if self._it is None:
      self._start()

  def close(self) -> None:
    it, self._it = self._it, None
    if it is not None and hasattr(it, "close"):
      it.close()


def default_batch_sharding(mesh):
  """Batch over the mesh's data-parallel axes (`data`, `fsdp` when present)."""
  from jax.sharding import NamedSharding, PartitionSpec

  axes = tuple(a for a in ("data", "fsdp") if a in mesh.axis_names)
  return NamedSharding(mesh, PartitionSpec(axes if axes else None))


def make_train_loader(
  config: Any, mesh, batch_sharding=None, *, length: int | None = None, with_index: bool = False
) -> GlobalBatchIterator:
  """The training loader for `config` (sections `sequence`, `data`) on `mesh`.

  batch_sharding: NamedSharding of the (global_batch, length) arrays (default: rows over
  `data` x `fsdp`); leaves with more dims get trailing None. length: overrides
  config.sequence.length (the 8192 phase). with_index adds `example_index` (B,) int32.
  """
  if batch_sharding is None:
    batch_sharding = default_batch_sharding(mesh)
  return GlobalBatchIterator(config, batch_sharding, length=length, with_index=with_index)
