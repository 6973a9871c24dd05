"""Print (or run) the command that starts pretraining on every host of a TPU pod.

    python -m experiments.launch_pod --config experiments/configs/p3sim_7b_v5e256.py \
        --tpu my-v5e-256 --zone us-west4-a --workdir gs://BUCKET/runs/psi7b [--run]

Every host runs the same `python -m experiments.pretrain ... --distributed`; on a TPU VM
jax.distributed.initialize() finds the coordinator and the other hosts by itself; each host
loads its rows of the global batch and the global arrays are assembled with
jax.make_array_from_process_local_data. The workdir and the token store live on gs://.
After a preemption, run the same command again: it resumes from the latest checkpoint.
The CPU tests run exactly this program with 2 processes on loopback standing in for hosts.
"""

from __future__ import annotations

import shlex
import subprocess

from absl import flags

from experiments import cli

CONFIG = flags.DEFINE_string(
  "config", "experiments/configs/p3sim_7b_v5e256.py", "Config file, relative to the checkout on the hosts."
)
TPU = flags.DEFINE_string("tpu", "p3sim-v5e-256", "TPU VM (pod slice) name.")
ZONE = flags.DEFINE_string("zone", "us-west4-a", "Zone of the TPU.")
PROJECT = flags.DEFINE_string("project", None, "GCP project (default: gcloud's).")
WORKDIR = flags.DEFINE_string("workdir", "gs://YOUR_BUCKET/p3sim/runs/psi7b", "Run directory.")
STORE = flags.DEFINE_string("store", None, "Token store URL (default: the config's data.store).")
REPO = flags.DEFINE_string("repo_dir", "~/p3sim-jax", "Checkout of this repository on each host.")
OVERRIDES = flags.DEFINE_multi_string("override", [], "Extra --config.a.b=v overrides.")
RUN = flags.DEFINE_bool("run", False, "Run the command instead of printing it.")


def pretrain_command() -> str:
  args = [
    "python",
    "-m",
    "experiments.pretrain",
    f"--config={CONFIG.value}",
    f"--workdir={WORKDIR.value}",
    "--distributed",
    "--cpu_devices=0",
  ]
  if STORE.value:
    args.append(f"--config.data.store={STORE.value}")
  args += OVERRIDES.value
  inner = f"cd {REPO.value} && " + " ".join(shlex.quote(a) for a in args)
  return inner


def gcloud_command() -> list[str]:
  cmd = [
    "gcloud",
    "compute",
    "tpus",
    "tpu-vm",
    "ssh",
    TPU.value,
    f"--zone={ZONE.value}",
    "--worker=all",
    f"--command={pretrain_command()}",
  ]
  if PROJECT.value:
    cmd.insert(5, f"--project={PROJECT.value}")
  return cmd


def main(argv):
  del argv
  cmd = gcloud_command()
  print(" ".join(shlex.quote(c) for c in cmd))
  if RUN.value:
    subprocess.run(cmd, check=True)


if __name__ == "__main__":
  cli.run(main)
