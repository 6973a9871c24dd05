"""WORKDIR/config.json: the pretraining run's own config, written when the run starts.

A resumed run and a rollout read it back to catch the one mistake that orbax would only
report as an opaque shape error: a checkpoint of one model restored into another.
Works for local and gs:// workdirs (etils.epath).
"""

from __future__ import annotations

import json

from etils import epath

FILE = "config.json"


def _plain(block) -> dict:
  """A config block as JSON-normal data (tuples become lists), for comparison."""
  d = block.to_dict() if hasattr(block, "to_dict") else dict(block)
  return json.loads(json.dumps(d, default=str))


def _saved(workdir: str) -> tuple[epath.Path, dict | None]:
  """(path, the parsed WORKDIR/config.json or None if there is none)."""
  path = epath.Path(workdir) / FILE
  if not path.exists():
    return path, None
  try:
    saved = json.loads(path.read_text())
  except ValueError as e:
    raise ValueError(f"{path} is not a pretraining config file ({e})") from e
  if not isinstance(saved, dict):
    raise ValueError(f"{path} is not a pretraining config file (a {type(saved).__name__}, not an object)")
  return path, saved


def saved_model_block(workdir: str) -> dict | None:
  path, saved = _saved(workdir)
  if saved is None:
    return None
  if "model" not in saved:
    raise ValueError(f"{path} is not a pretraining config file (no 'model' block)")
  return saved["model"]


def saved_data_field(workdir: str, key: str, default):
  """The run's own data.<key> from WORKDIR/config.json (`default` if no config or no such field:
  a run from before the field existed)."""
  _, saved = _saved(workdir)
  return default if saved is None else saved.get("full", {}).get("data", {}).get(key, default)


def model_differences(workdir: str, model_block) -> dict[str, tuple]:
  """{field: (saved, given)} where the run in `workdir` had another model; {} if none saved."""
  saved = saved_model_block(workdir)
  if saved is None:
    return {}
  given = _plain(model_block)
  return {k: (saved.get(k), given.get(k)) for k in sorted(set(saved) | set(given)) if saved.get(k) != given.get(k)}


def check_same_model(workdir: str, model_block, what: str) -> None:
  diffs = model_differences(workdir, model_block)
  if diffs:
    text = ", ".join(f"{k}: run {a!r} vs {what} {b!r}" for k, (a, b) in diffs.items())
    raise ValueError(
      f"workdir {workdir!r} was trained with another model ({text}); "
      f"pass the run's own config (see {workdir}/{FILE}) or use a fresh workdir"
    )


def save(workdir: str, config) -> None:
  """Write the whole config (model block first-class) to WORKDIR/config.json."""
  path = epath.Path(workdir)
  path.mkdir(parents=True, exist_ok=True)
  full = json.loads(config.to_json_best_effort())
  (path / FILE).write_text(json.dumps({"model": _plain(config.model), "full": full}, indent=1))
