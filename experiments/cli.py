"""The one command-line mechanism for every entry point.

Configs are Python files under experiments/configs/ that define `get_config()`
returning an ml_collections ConfigDict. Any field can be overridden:

    python -m experiments.NAME --config experiments/configs/tiny.py --config.train.steps=3

ml_collections' config_flags rejects unknown keys and values of the wrong type
with a message naming the field. `run(main)` parses flags and calls
`main(config)` after applying `post_overrides` (for entry points that keep a few
short flags such as --out for convenience).
"""
from __future__ import annotations

import os
from typing import Callable

from absl import app, flags
from ml_collections import ConfigDict, config_flags

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")


def config_path(name: str) -> str:
    """Absolute path of experiments/configs/NAME.py, so defaults work from any cwd."""
    return os.path.join(CONFIG_DIR, f"{name}.py")


def define_config(default: str, name: str = "config") -> flags.FlagHolder:
    """Declare `--config` (a path to a config file) with `--config.a.b=v` overrides."""
    return config_flags.DEFINE_config_file(
        name, config_path(default), f"Python config file (default: configs/{default}.py).",
        lock_config=True)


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


def run(main: Callable[[list[str]], None]) -> None:
    app.run(main)
