"""Two JAX processes on 127.0.0.1 (CPU backend, 2 devices each) share one global batch.

Each host must read only its rows, the assembled global arrays must hold the right
examples, and an orbax resume must continue with exactly the batches that follow.
Run as a script, this file is one host (see `_host`).
"""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

GLOBAL_BATCH, STEPS = 8, 4
KEYS = ("tokens", "positions", "modality", "loss_weights")


def _host(pid: int, port: int, store: str, ckpt: str, out: str) -> None:
  import jax

  jax.distributed.initialize(
    coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid, initialization_timeout=120
  )
  import grain
  import orbax.checkpoint as ocp
  from jax.sharding import Mesh

  from data_pipeline.loader import make_train_loader
  from tests.fixtures.data import tiny_config

  assert jax.process_count() == 2 and jax.device_count() == 4 and jax.local_device_count() == 2
  config = tiny_config(store, global_batch=GLOBAL_BATCH)
  mesh = Mesh(np.array(jax.devices()).reshape(2, 2, 1), ("data", "fsdp", "tensor"))
  loader = make_train_loader(config, mesh, with_index=True)
  report = {"rows": loader.rows, "indices": [], "content_ok": True}

  def take(it):
    b = next(it)
    got = {}
    for shard in b["example_index"].addressable_shards:
      for r, idx in zip(range(*shard.index[0].indices(GLOBAL_BATCH)), np.asarray(shard.data)):
        got[r] = int(idx)
    for k in KEYS:
      for shard in b[k].addressable_shards:
        rows = range(*shard.index[0].indices(GLOBAL_BATCH))
        for r, data in zip(rows, np.asarray(shard.data)):
          if not np.array_equal(data, it.examples[got[r]][k]):
            report["content_ok"] = False
    return b, got

  mngr = ocp.CheckpointManager(ckpt, options=ocp.CheckpointManagerOptions(enable_async_checkpointing=False))
  after = []
  for step in range(STEPS):
    if step == 2:
      mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(loader)))
      mngr.wait_until_finished()
    b, got = take(loader)
    report["indices"] += sorted(got.values())
    assert sorted(got) == loader.rows
    if step >= 2:
      after.append({k: np.asarray(s.data).tolist() for k in KEYS for s in b[k].addressable_shards[:1]})
  fresh = make_train_loader(config, mesh, with_index=True)
  mngr.restore(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
  resumed = []
  for _ in range(2):
    b, _ = take(fresh)
    resumed.append({k: np.asarray(s.data).tolist() for k in KEYS for s in b[k].addressable_shards[:1]})
  report["resume_ok"] = resumed == after and fresh.step == STEPS
  mngr.close()
  with open(out, "w") as f:
    json.dump(report, f)
  jax.distributed.shutdown()


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_two_hosts_share_the_global_batch(tmp_path):
  from tests.fixtures.data import build_tiny_store

  build_tiny_store(str(tmp_path / "clips"), str(tmp_path / "store"))
  port = _free_port()
  env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2")
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
  procs = [
    subprocess.Popen(
      [
        sys.executable,
        os.path.abspath(__file__),
        str(i),
        str(port),
        str(tmp_path / "store"),
        str(tmp_path / "ckpt"),
        str(tmp_path / f"host{i}.json"),
      ],
      env=env,
      cwd=root,
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
    )
    for i in range(2)
  ]
  logs = []
  for p in procs:
    try:
      logs.append(p.communicate(timeout=240)[0])
    except subprocess.TimeoutExpired:
      for q in procs:
        q.kill()
      pytest.fail("multi-host loader test timed out")
  for p, log in zip(procs, logs):
    assert p.returncode == 0, log[-3000:]
  r0, r1 = (json.load(open(tmp_path / f"host{i}.json")) for i in range(2))
  assert r0["rows"] == [0, 1, 2, 3] and r1["rows"] == [4, 5, 6, 7]
  assert not set(r0["indices"]) & set(r1["indices"])  # no example read twice
  assert sorted(r0["indices"] + r1["indices"]) == list(range(GLOBAL_BATCH * STEPS))
  assert r0["content_ok"] and r1["content_ok"]
  assert r0["resume_ok"] and r1["resume_ok"]


if __name__ == "__main__":
  _host(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5])
