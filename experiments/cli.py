"""The one command-line mechanism for every entry point.

Configs are Python files under experiments/configs/ that define `get_config()`
returning an ml_collections ConfigDict. Any field can be overridden:

    python -m experiments.NAME --config experiments/configs/tiny.py --config.train.steps=3

ml_collections' config_flags rejects unknown keys and values of the wrong type
with a message naming the field. `run(main)` parses the flags, sets up the process
(experiments/process_setup.py: it may re-execute the interpreter once) and calls `main(argv)`.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable

from absl import app, flags
from ml_collections import ConfigDict, config_flags

from experiments import process_setup

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")


def config_path(name: str) -> str:
  """Absolute path of experiments/configs/NAME.py, so defaults work from any cwd."""
  return os.path.join(CONFIG_DIR, f"{name}.py")


def define_config(default: str, name: str = "config") -> flags.FlagHolder:
  """Declare `--config` (a path to a config file) with `--config.a.b=v` overrides."""
  try:  # config_flags already applies the command line's overrides here
    return config_flags.DEFINE_config_file(
      name, config_path(default), f"Python config file (default: configs/{default}.py).", lock_config=True
    )
  except (KeyError, AttributeError) as e:
    _exit_unknown_field(e, sys.argv)


def load_config_file(path: str) -> ConfigDict:
  """A config file's get_config() outside flag parsing; `path:arg` calls get_config(arg), as
  --config=path:arg does."""
  import importlib.util

  arg = None
  if ":" in os.path.basename(path):
    path, arg = path.rsplit(":", 1)
  spec = importlib.util.spec_from_file_location("p3sim_config_file", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config() if arg is None else module.get_config(arg)


def set_if_given(config: ConfigDict, dotted: str, value) -> None:
  """Apply a convenience flag (e.g. --out) onto the config when the user gave it."""
  if value is None:
    return
  node = config
  *parents, leaf = dotted.split(".")
  for p in parents:
    node = node[p]
  if leaf not in node:
    raise KeyError(f"config has no field {dotted!r}")
  node[leaf] = type(node[leaf])(value) if node[leaf] is not None else value


def _parse_flags(argv: list[str]) -> list[str]:
  """absl's parser, with a clear message for `--config.x=v` naming a field that does not exist.

  (config_flags raises a bare KeyError/AttributeError there; wrong types already give
  a flags error naming the field.)
  """
  try:
    return flags.FLAGS(argv)
  except (KeyError, AttributeError) as e:
    _exit_unknown_field(e, argv)


def _exit_unknown_field(error: Exception, argv: list[str]):
  key = str(error).strip("\"'")
  bad = [a for a in argv[1:] if a.startswith("--") and key in a.split("=")[0].split(".")]
  raise SystemExit(
    f"error: unknown config field {key!r} in {' '.join(bad) or argv[1:]}; see the config file for the fields it defines"
  ) from None


def run(
  main: Callable[[list[str]], None],
  *,
  cpu_devices: flags.FlagHolder | None = None,
  tpu_compile_only: bool = False,
  defer_signals: bool = False,
) -> None:
  """Parse the flags, then `process_setup.configure` (before anything starts JAX; on a CPU host
  it re-executes the interpreter once, see experiments/process_setup.py), then `main(argv)`.

  cpu_devices: the flag giving the number of simulated CPU devices (experiments.pretrain's
  --cpu_devices); None leaves the device count alone. tpu_compile_only: the process compiles
  for an absent TPU (experiments.plan). defer_signals: SIGTERM/SIGINT from here on are recorded
  for the training loop's PreemptionWatch instead of raising (p3sim_jax/train/preemption.py
  says why); the entry point must not import JAX before this call."""
  from p3sim_jax.train import preemption  # JAX-free

  if defer_signals:
    preemption.defer_signals()

  def set_up_then_main(argv):
    # The set-up may re-execute the process, which would forget a recorded signal.
    with preemption.held_across_exec() if defer_signals else contextlib.nullcontext():
      process_setup.configure(
        cpu_devices=None if cpu_devices is None else cpu_devices.value, tpu_compile_only=tpu_compile_only
      )
    return main(argv)

  app.run(set_up_then_main, flags_parser=_parse_flags)
