"""The one config mechanism: Python config files with --config.a.b=v overrides."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args):
  return subprocess.run(
    [sys.executable, "-m", "experiments.make_synthetic", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
  )


def test_make_synthetic_overrides_resume_and_sheet(tmp_path):
  out, sheet = tmp_path / "clips", tmp_path / "sheet.png"
  r = _run(
    "--out",
    str(out),
    "--clips",
    "2",
    "--size",
    "32",
    "--frames",
    "2",
    "--seed",
    "40",
    "--contact-sheet",
    str(sheet),
    "--config.world.max_objects=2",
  )
  assert r.returncode == 0, r.stderr
  summary = json.loads(r.stdout.strip().splitlines()[-1])
  assert summary["clips"] == 2 and summary["frames"] == 4 and summary["frames_per_s"] > 0
  from data_pipeline.clip_format import list_clips, load_clip

  clips = [load_clip(p) for p in list_clips(str(out))]
  assert [c.name for c in clips] == ["synthetic_000040", "synthetic_000041"]
  assert all(c.size == (32, 32) and c.num_frames == 2 and len(c.object_labels) <= 2 for c in clips)
  from PIL import Image

  assert Image.open(sheet).size[1] == 2 * (32 + 2)  # one row per clip
  # A second run skips what is on disk.
  r = _run("--out", str(out), "--clips", "2", "--size", "32", "--frames", "2", "--seed", "40")
  assert json.loads(r.stdout.strip().splitlines()[-1])["clips"] == 0
  again = load_clip(str(out / "synthetic_000040"))
  np.testing.assert_array_equal(again.rgb, clips[0].rgb)


@pytest.mark.slow
def test_make_synthetic_workers_write_the_same_clips_as_one_process(tmp_path):
  from data_pipeline.clip_format import list_clips, load_clip

  common = ["--clips", "3", "--size", "32", "--frames", "2", "--seed", "7", "--config.world.max_objects=2"]
  for workers in (1, 2):
    r = _run("--out", str(tmp_path / f"w{workers}"), "--workers", str(workers), *common)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["clips"] == 3
  one, two = ([load_clip(p) for p in list_clips(str(tmp_path / f"w{w}"))] for w in (1, 2))
  assert [c.name for c in one] == [c.name for c in two] == [f"synthetic_{s:06d}" for s in (7, 8, 9)]
  for a, b in zip(one, two):
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
  r = _run("--out", str(tmp_path / "bad"), "--workers", "-1", *common)
  assert r.returncode != 0 and "--workers must be an integer >= 0" in r.stderr


def test_unknown_field_and_wrong_type_fail_clearly(tmp_path):
  r = _run("--out", str(tmp_path), "--config.world.bogus=3")
  assert r.returncode != 0 and "unknown config field 'bogus'" in r.stderr
  r = _run("--out", str(tmp_path), "--config.world.size=abc")
  assert r.returncode != 0 and "config.world.size" in r.stderr


@pytest.mark.parametrize(
  "env,applied",
  [
    ({"JAX_PLATFORMS": "cpu"}, True),
    ({"JAX_PLATFORMS": "tpu"}, False),
    ({"JAX_PLATFORMS": "cpu", "P3SIM_CPU_RUNTIME": "0"}, False),
  ],
)
def test_cpu_runtime_reexecutes_with_malloc_tunables_only_for_host_runs(env, applied):
  from experiments import cpu_runtime

  code = (
    "import os, sys; from experiments import cpu_runtime; cpu_runtime.configure(); "
    "print(os.environ.get('GLIBC_TUNABLES'), os.environ.get('XLA_FLAGS'), sys.argv[1:])"
  )
  clean = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "XLA_FLAGS", "P3SIM_CPU_RUNTIME_APPLIED")}
  r = subprocess.run(
    [sys.executable, "-c", code, "arg1"], env={**clean, **env}, cwd=ROOT, capture_output=True, text=True, timeout=120
  )
  assert r.returncode == 0, r.stderr
  if applied:
    assert all(t in r.stdout for t in cpu_runtime.TUNABLES)
    assert "['arg1']" in r.stdout  # the re-executed program kept its argv
  else:
    assert r.stdout.startswith("None None")


def test_force_host_devices_gives_the_backend_that_many_cpu_devices_and_replaces_an_earlier_count():
  code = (
    "import os; from experiments import cpu_runtime; cpu_runtime.force_host_devices(3); import jax; "
    "print(len(jax.devices()), os.environ['XLA_FLAGS'])"
  )
  env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=8")
  r = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  count, flags_after = r.stdout.split(" ", 1)
  assert count == "3" and flags_after.split() == ["--xla_force_host_platform_device_count=3"]
