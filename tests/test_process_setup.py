"""Process set-up happens in one place (experiments/process_setup.py, called by cli.run), never
at import time."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A minimal entry point: one flag for the simulated device count, main reports what JAX sees.
ENTRY = """
import json, os, jax
from absl import flags
from experiments import cli
N = flags.DEFINE_integer("cpu_devices", 8, "")
def main(argv):
  print(json.dumps(dict(devices=jax.device_count(), xla_flags=os.environ.get("XLA_FLAGS", ""))))
cli.run(main, cpu_devices=N)
"""


def _python(code, *args, env=None):
  clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "GLIBC_TUNABLES", "P3SIM_CPU_RUNTIME_APPLIED")}
  # P3SIM_CPU_RUNTIME=0: no malloc re-execution (tests/test_cli.py covers that part).
  clean.update(JAX_PLATFORMS="cpu", P3SIM_CPU_RUNTIME="0", **(env or {}))
  return subprocess.run(
    [sys.executable, "-c", code, *args], env=clean, cwd=ROOT, capture_output=True, text=True, timeout=300
  )


def test_cli_run_sets_the_simulated_device_count_before_jax_starts():
  r = _python(ENTRY, "--cpu_devices=3")
  assert r.returncode == 0, r.stderr
  assert json.loads(r.stdout.strip().splitlines()[-1])["devices"] == 3
  # A count the user already put in XLA_FLAGS wins; 0 leaves XLA_FLAGS alone.
  r = _python(ENTRY, "--cpu_devices=3", env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
  assert json.loads(r.stdout.strip().splitlines()[-1])["devices"] == 2
  r = _python(ENTRY, "--cpu_devices=0")
  out = json.loads(r.stdout.strip().splitlines()[-1])
  assert out["devices"] == 1 and "device_count" not in out["xla_flags"]


def test_configure_refuses_to_run_after_the_backend_started():
  code = "import jax; jax.devices(); from experiments import process_setup; process_setup.configure(cpu_devices=2)"
  r = _python(code)
  assert r.returncode != 0 and "before JAX's backend starts" in r.stderr


def test_importing_entry_points_changes_nothing_about_the_process():
  code = """
import json, os, sys
import jax, ml_collections  # third-party imports set a few variables of their own (TF_CPP_*)
from absl import flags
before, argv = dict(os.environ), list(sys.argv)
import experiments.pretrain, experiments.rollout, experiments.cli
flags_defined = sorted(f for f in flags.FLAGS if f.startswith(("config", "workdir", "cpu_devices")))
import experiments.plan  # (sets no environment variable, defines no flag)
print(json.dumps(dict(env=[k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k)],
                      flags=flags_defined)))
"""
  r = _python(code)
  assert r.returncode == 0, r.stderr
  assert json.loads(r.stdout.strip().splitlines()[-1]) == dict(env=[], flags=[])


def test_compile_only_tpu_environment_is_set_unless_the_user_set_it():
  code = (
    "import json, os; from experiments import process_setup; process_setup.configure(tpu_compile_only=True); "
    "print(json.dumps({k: os.environ.get(k) for k in process_setup.TPU_COMPILE_ONLY_ENV}))"
  )
  clean = {k: v for k, v in os.environ.items() if not k.startswith("TPU_")}
  r = subprocess.run(
    [sys.executable, "-c", code],
    env=dict(clean, P3SIM_CPU_RUNTIME="0", TPU_ACCELERATOR_TYPE="v4-8"),
    cwd=ROOT,
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert r.returncode == 0, r.stderr
  assert json.loads(r.stdout) == {"TPU_WORKER_HOSTNAMES": "localhost", "TPU_ACCELERATOR_TYPE": "v4-8"}
