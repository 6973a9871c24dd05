"""The grain loader on 8 simulated devices: global arrays, content, orbax resume, workers."""

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from data_pipeline.loader import make_train_loader, process_rows
from tests.fixtures.data import build_tiny_store, tiny_config

KEYS = ("tokens", "positions", "modality", "loss_weights")


@pytest.fixture(scope="module")
def config(tmp_path_factory):
  d = tmp_path_factory.mktemp("loader")
  build_tiny_store(str(d / "clips"), str(d / "store"))
  return tiny_config(str(d / "store"), global_batch=8)


@pytest.fixture(scope="module")
def mesh():
  return Mesh(np.array(jax.devices()).reshape(2, 4, 1), ("data", "fsdp", "tensor"))


def local(batch):
  return {k: np.asarray(v) for k, v in batch.items()}


def test_global_batch_content_and_sharding(config, mesh):
  loader = make_train_loader(config, mesh, with_index=True)
  b0, b1 = next(loader), next(loader)
  assert b0["tokens"].shape == (8, 256) and b0["positions"].shape == (8, 256, 4)
  assert b0["tokens"].sharding.spec == P(("data", "fsdp"), None)
  assert b0["positions"].sharding.spec == P(("data", "fsdp"), None, None)
  assert {k: b0[k].dtype for k in KEYS} == {
    "tokens": np.int32,
    "positions": np.int32,
    "modality": np.int32,
    "loss_weights": np.float32,
  }
  np.testing.assert_array_equal(np.asarray(b1["example_index"]), np.arange(8, 16))
  # Row j of step s is global example s * 8 + j, built by the same builder.
  ds = loader.examples
  for j in (0, 5):
    ex = ds[8 + j]
    for k in KEYS:
      np.testing.assert_array_equal(np.asarray(b1[k])[j], ex[k])
  assert not np.array_equal(np.asarray(b0["tokens"]), np.asarray(b1["tokens"]))


def test_batch_must_split_over_the_sharding(config, mesh):
  bad = config.copy_and_resolve_references()
  bad.data.global_batch = 6
  with pytest.raises(ValueError, match="global batch 6 does not split"):
    make_train_loader(bad, mesh)


def test_rows_follow_the_sharding(mesh):
  sh = NamedSharding(mesh, P("data"))
  assert process_rows(sh, 8, 16) == list(range(8))  # one process holds every row
  sub = Mesh(np.array(jax.devices()[:4]).reshape(4), ("data",))
  assert process_rows(NamedSharding(sub, P("data")), 8, 16) == list(range(8))


def test_orbax_resume_gives_the_same_batches(config, mesh, tmp_path):
  loader = make_train_loader(config, mesh)
  for _ in range(2):
    next(loader)
  with ocp.CheckpointManager(
    tmp_path / "ckpt", options=ocp.CheckpointManagerOptions(enable_async_checkpointing=False)
  ) as m:
    m.save(
      2,
      args=ocp.args.Composite(
        state=ocp.args.StandardSave({"w": np.arange(3)}), data=grain.checkpoint.CheckpointSave(loader)
      ),
    )
  expected = [local(next(loader)) for _ in range(2)]
  fresh = make_train_loader(config, mesh)
  with ocp.CheckpointManager(tmp_path / "ckpt") as m:
    restored = m.restore(
      2, args=ocp.args.Composite(state=ocp.args.StandardRestore(), data=grain.checkpoint.CheckpointRestore(fresh))
    )
  np.testing.assert_array_equal(restored["state"]["w"], np.arange(3))
  assert fresh.step == 2
  for want in expected:
    got = local(next(fresh))
    for k in KEYS:
      np.testing.assert_array_equal(got[k], want[k])
  other = config.copy_and_resolve_references()
  other.data.seed = 9
  with pytest.raises(ValueError, match="seed"):
    make_train_loader(other, mesh).set_state(loader.get_state())


def test_worker_processes_change_nothing(config, mesh):
  base = make_train_loader(config, mesh)
  want = [base.next_local() for _ in range(2)]
  cfg = config.copy_and_resolve_references()
  cfg.data.worker_count = 2
  with_workers = make_train_loader(cfg, mesh)
  try:
    got = [with_workers.next_local() for _ in range(2)]
  finally:
    with_workers.close()
  for g, w in zip(got, want):
    for k in KEYS:
      np.testing.assert_array_equal(g[k], w[k])
