"""The clip format on disk: one directory per clip, one `.npy` per array, `meta.json`.

Synthetic clips and real ones (video frames with depth/flow from any estimator, or
datasets with ground-truth depth) share this format, and `load_clip` validates both.
The table of arrays is in docs/interfaces.md. Conventions (docs/design.md §3): OpenCV
cameras, world-from-camera poses, z-depth, forward flow t -> t+1 as (dx, dy).

Writes are atomic: a clip is written to a hidden sibling directory and renamed into
place, so a directory that looks like a clip is always a complete clip.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

from geometry import validation
from geometry.validation import se3_problem
from p3sim_jax.atomic_dir import atomic_directory

FORMAT_NAME = "p3sim-clip"
FORMAT_VERSION = 1
META_FILE = "meta.json"


class ClipFormatError(ValueError):
  """A clip on disk (or in memory) that does not follow the format. Names clip and field."""


@dataclasses.dataclass
class Clip:
  """One clip in memory. Optional fields are None when the clip lacks them."""

  rgb: np.ndarray  # (T, H, W, 3) float32 in [0, 1]
  K: np.ndarray  # (3, 3) float64, pixels
  poses: np.ndarray  # (T, 4, 4) float64, world-from-camera
  depth: np.ndarray | None = None  # (T, H, W) float32 z-depth, 0 = no measurement
  seg: np.ndarray | None = None  # (T, H, W) int32, 0 = background
  flow: np.ndarray | None = None  # (T-1, H, W, 2) float32, t -> t+1
  flow_valid: np.ndarray | None = None  # (T-1, H, W) bool
  object_poses: np.ndarray | None = None  # (T, N, 4, 4) float64, world-from-object
  object_labels: np.ndarray | None = None  # (N,) int32
  meta: dict[str, Any] = dataclasses.field(default_factory=dict)

  @property
  def num_frames(self) -> int:
    return self.rgb.shape[0]

  @property
  def size(self) -> tuple[int, int]:
    return self.rgb.shape[1], self.rgb.shape[2]

  @property
  def name(self) -> str:
    return str(self.meta.get("name", "<unnamed clip>"))

  def motions(self, t0: int, t1: int) -> dict[int, np.ndarray] | None:
    """{label: world-frame SE(3) moving that object from frame t0 to frame t1}.

    The background (label 0) is static by construction and maps to identity.
    None when the clip carries no object poses (motion unknown).
    """
    if self.object_poses is None:
      return None
    out = {0: np.eye(4)}
    for i, label in enumerate(self.object_labels):
      out[int(label)] = self.object_poses[t1, i] @ np.linalg.inv(self.object_poses[t0, i])
    return out


# name -> (dtype on disk, shape template). Letters are bound consistently across fields.
_FIELDS: dict[str, tuple[np.dtype, tuple]] = {
  "rgb": (np.dtype(np.uint8), ("T", "H", "W", 3)),
  "K": (np.dtype(np.float64), (3, 3)),
  "poses": (np.dtype(np.float64), ("T", 4, 4)),
  "depth": (np.dtype(np.float32), ("T", "H", "W")),
  "seg": (np.dtype(np.int32), ("T", "H", "W")),
  "flow": (np.dtype(np.float32), ("T-1", "H", "W", 2)),
  "flow_valid": (np.dtype(np.bool_), ("T-1", "H", "W")),
  "object_poses": (np.dtype(np.float64), ("T", "N", 4, 4)),
  "object_labels": (np.dtype(np.int32), ("N",)),
}
_REQUIRED = ("rgb", "K", "poses")


def check_se3(m: np.ndarray, what: str, atol: float = 1e-5) -> None:
  """Raise ClipFormatError unless every (..., 4, 4) matrix in `m` is a rigid transform."""
  problem = se3_problem(m, atol)
  if problem:
    raise ClipFormatError(f"{what}: {problem}")


def _check_shape(name: str, arr: np.ndarray, dims: dict[str, int], clip: str) -> None:
  template = _FIELDS[name][1]
  if arr.ndim != len(template):
    raise ClipFormatError(
      f"clip {clip!r}, field {name!r}: expected {len(template)} dims {template}, got shape {arr.shape}"
    )
  for axis, (want, got) in enumerate(zip(template, arr.shape)):
    if isinstance(want, int):
      ok = want == got
    elif want == "T-1":
      ok = got == dims["T"] - 1
    else:
      ok = dims.setdefault(want, got) == got
    if not ok:
      raise ClipFormatError(
        f"clip {clip!r}, field {name!r}: axis {axis} should be {want} (bound to {dims}), got shape {arr.shape}"
      )


def validate(clip: Clip) -> None:
  """Check shapes, dtypes, finiteness and SE(3) of an in-memory clip (float rgb)."""
  name = clip.name
  if clip.rgb.dtype != np.float32:
    raise ClipFormatError(f"clip {name!r}, field 'rgb': expected float32 in [0, 1], got {clip.rgb.dtype}")
  dims: dict[str, int] = {}
  for field in _FIELDS:
    arr = getattr(clip, field)
    if arr is None:
      if field in _REQUIRED:
        raise ClipFormatError(f"clip {name!r}: required field {field!r} is missing")
      continue
    _check_shape(field, arr, dims, name)
    if field != "rgb" and arr.dtype != _FIELDS[field][0]:
      raise ClipFormatError(f"clip {name!r}, field {field!r}: expected dtype {_FIELDS[field][0]}, got {arr.dtype}")
  # The validity contract (docs/validity.md), shared with the codecs, the simulator and Gamma.
  problems = {
    "rgb": validation.rgb_problem(clip.rgb),
    "K": validation.intrinsics_problem(clip.K),
    "depth": None if clip.depth is None else validation.depth_problem(clip.depth),
    "flow": None if clip.flow is None else validation.flow_problem(clip.flow, clip.flow_valid),
  }
  for field, problem in problems.items():
    if problem:
      raise ClipFormatError(f"clip {name!r}, field {field!r}: {problem}")
  for field in ("poses", "object_poses"):
    if getattr(clip, field) is not None:
      check_se3(getattr(clip, field), f"clip {name!r}, field {field!r}")
  if (clip.flow is None) != (clip.flow_valid is None):
    raise ClipFormatError(f"clip {name!r}: 'flow' and 'flow_valid' must come together")
  if (clip.object_poses is None) != (clip.object_labels is None):
    raise ClipFormatError(f"clip {name!r}: 'object_poses' and 'object_labels' must come together")


def save_clip(clip: Clip, path: str) -> None:
  """Validate and write `clip` to directory `path` atomically (tmp sibling + rename)."""
  validate(clip)
  path = os.path.abspath(path)
  with atomic_directory(path) as tmp:
    for field in _FIELDS:
      arr = getattr(clip, field)
      if arr is None:
        continue
      if field == "rgb":
        arr = np.round(arr * 255.0).astype(np.uint8)
      np.save(os.path.join(tmp, f"{field}.npy"), arr)
    meta = dict(
      clip.meta,
      format=FORMAT_NAME,
      version=FORMAT_VERSION,
      frames=clip.num_frames,
      height=clip.size[0],
      width=clip.size[1],
    )
    meta.setdefault("name", os.path.basename(path))
    with open(os.path.join(tmp, META_FILE), "w") as f:
      json.dump(meta, f, indent=1, sort_keys=True)


def is_clip_dir(path: str) -> bool:
  return os.path.isfile(os.path.join(path, META_FILE)) and not os.path.basename(path).startswith(".")


def list_clips(root: str) -> list[str]:
  """Sorted clip directories under `root` (hidden, in-progress directories excluded)."""
  if not os.path.isdir(root):
    raise ClipFormatError(f"clip root {root!r} is not a directory")
  return sorted(os.path.join(root, d) for d in os.listdir(root) if is_clip_dir(os.path.join(root, d)))


def list_clip_dirs(root: str) -> list[str]:
  """Every visible subdirectory of `root`, sorted: the clips, and directories meant to be clips
  that lack meta.json (which a reader should report by name rather than leave out)."""
  if not os.path.isdir(root):
    raise ClipFormatError(f"clip root {root!r} is not a directory")
  return sorted(
    os.path.join(root, d) for d in os.listdir(root) if not d.startswith(".") and os.path.isdir(os.path.join(root, d))
  )


def load_clip(path: str, fields: tuple[str, ...] | None = None) -> Clip:
  """Read and validate the clip at `path`. `fields` limits which optional arrays are read."""
  name = os.path.basename(os.path.normpath(path))
  meta_path = os.path.join(path, META_FILE)
  if not os.path.isfile(meta_path):
    raise ClipFormatError(f"clip {name!r}: missing {META_FILE} in {path!r}")
  try:
    with open(meta_path) as f:
      meta = json.load(f)
  except (OSError, ValueError) as e:  # ValueError: JSONDecodeError, UnicodeDecodeError
    raise ClipFormatError(f"clip {name!r}: corrupt {META_FILE}: {e}") from e
  if not isinstance(meta, dict):
    raise ClipFormatError(f"clip {name!r}: {META_FILE} must be a JSON object, got {type(meta).__name__}")
  if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
    raise ClipFormatError(
      f"clip {name!r}: not a {FORMAT_NAME} v{FORMAT_VERSION} clip "
      f"(format={meta.get('format')!r}, version={meta.get('version')!r})"
    )
  meta["name"] = name
  arrays: dict[str, np.ndarray] = {}
  for field, (dtype, _) in _FIELDS.items():
    file = os.path.join(path, f"{field}.npy")
    if fields is not None and field not in fields and field not in _REQUIRED:
      continue
    if not os.path.exists(file):
      if field in _REQUIRED:
        raise ClipFormatError(f"clip {name!r}: required field {field!r} is missing ({file})")
      continue
    try:
      arr = np.load(file, allow_pickle=False)
    except Exception as e:  # truncated or garbage file
      raise ClipFormatError(f"clip {name!r}, field {field!r}: cannot read {file}: {e}") from e
    if arr.dtype != dtype:
      raise ClipFormatError(f"clip {name!r}, field {field!r}: expected dtype {dtype}, got {arr.dtype}")
    arrays[field] = arr
  if meta.get("frames") != arrays["rgb"].shape[0]:
    raise ClipFormatError(
      f"clip {name!r}: {META_FILE} says frames={meta.get('frames')!r}, rgb.npy has {arrays['rgb'].shape[0]}"
    )
  arrays["rgb"] = arrays["rgb"].astype(np.float32) / 255.0
  clip = Clip(meta=meta, **arrays)
  validate(clip)
  return clip
