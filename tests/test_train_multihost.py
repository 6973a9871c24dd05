"""What runs on a pod, with 2 processes on loopback standing in for hosts: each process
owns 4 of the 8 CPU devices, loads only its rows of the global batch, and both train the
same FSDP-sharded model through experiments.pretrain; the run matches a single-process
run on 8 devices step for step."""

import json
import os
import socket
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OVERRIDES = [
  "--config.data.source=synthetic_tokens",
  "--config.train.steps=2",
  "--config.train.log_every=1",
  "--config.sequence.length=32",
  "--config.data.final_seq_len=0",
  "--config.data.synthetic.grid=2",
  "--config.data.synthetic.codebook=16",
  "--config.model.d_model=32",
  "--config.model.num_layers=1",
  "--config.model.mlp_dim=64",
  "--config.model.head_dim=8",
  "--config.model.compute_dtype=float32",
  "--config.train.microbatches=1",
  "--config.checkpoint.async_save=False",
]


def _env(devices):
  env = dict(os.environ)
  env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
  env["JAX_PLATFORMS"] = "cpu"
  env["PYTHONPATH"] = ROOT
  return env


def _cmd(workdir, *extra):
  return [
    sys.executable,
    "-m",
    "experiments.pretrain",
    "--config=experiments/configs/tiny.py",
    f"--workdir={workdir}",
    "--cpu_devices=0",
    *OVERRIDES,
    *extra,
  ]


def _same_config_in_process():
  """The config the subprocesses build from tiny.py + OVERRIDES, for the 1-process run."""
  from experiments.configs import tiny

  c = tiny.get_config()
  for o in OVERRIDES:
    key, value = o[len("--config.") :].split("=")
    node = c
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = type(node[leaf])(value) if not isinstance(node[leaf], bool) else value == "True"
  return c


def test_two_processes_on_loopback_match_one_process(tmp_path):
  from data_pipeline.psi_data import make_source
  from p3sim_jax import parallel
  from p3sim_jax.train.loop import train

  with socket.socket() as sock:  # a free port for the coordinator
    sock.bind(("localhost", 0))
    port = sock.getsockname()[1]
  multi, single = str(tmp_path / "multi"), str(tmp_path / "single")
  procs = [
    subprocess.Popen(
      _cmd(multi, "--distributed", f"--coordinator_address=localhost:{port}", "--num_processes=2", f"--process_id={i}"),
      cwd=ROOT,
      env=_env(4),
      stdout=subprocess.PIPE,
      stderr=subprocess.STDOUT,
      text=True,
    )
    for i in range(2)
  ]
  config = _same_config_in_process()  # meanwhile: one process, 8 devices
  mesh = parallel.make_mesh(config.mesh)
  train(config, single, make_source(config, mesh), mesh=mesh)
  outs = [p.communicate(timeout=600)[0] for p in procs]
  for p, out in zip(procs, outs):
    assert p.returncode == 0, out[-3000:]
  rows = lambda d: [json.loads(l) for l in open(os.path.join(d, "metrics.jsonl"))]
  a, b = rows(multi), rows(single)
  assert [r["step"] for r in a] == [1, 2] == [r["step"] for r in b]
  for ra, rb in zip(a, b):
    assert abs(ra["loss"] - rb["loss"]) <= 1e-5 * abs(rb["loss"]), (ra, rb)
  assert os.path.isdir(os.path.join(multi, "checkpoints", "2"))
