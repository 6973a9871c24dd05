"""What a token store's index.json must hold (the loader trusts nothing else it reads).

`index_problem(index)` says what is wrong with a parsed index.json, or None; TokenStore
raises StoreError with it, so a damaged index is a named error, never a KeyError or an
AttributeError deep in the loader.
"""

from __future__ import annotations

from typing import Any


def index_problem(index: Any) -> str | None:
  if not isinstance(index, dict):
    return f"expected a JSON object, got {type(index).__name__}"
  for k in ("image_size", "patch_size", "grid"):
    v = index.get(k)
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
      return f"{k!r} must be a positive integer, got {v!r}"
  mods, names, clips = index.get("modalities"), index.get("clip_names"), index.get("clips")
  if not isinstance(mods, dict) or not all(
    isinstance(v, dict) and {"n_codes", "codebook_size", "dtype"} <= set(v) for v in mods.values()
  ):
    return "'modalities' must map each modality to {n_codes, codebook_size, dtype, ...}"
  if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
    return "'clip_names' must be a list of names"
  keys = ["row", "frames"] + [f"has_{m}" for m in mods]
  if not isinstance(clips, dict) or not all(isinstance(clips.get(k), list) for k in keys):
    return f"'clips' must hold the lists {keys}"
  if len({len(clips[k]) for k in keys}) != 1:
    return f"the lists of 'clips' have different lengths {[len(clips[k]) for k in keys]}"
  if not all(isinstance(r, int) and 0 <= r < len(names) for r in clips["row"]):
    return f"'clips.row' must index 'clip_names' (0..{len(names) - 1})"
  if not all(isinstance(t, int) and t > 0 for t in clips["frames"]):
    return "'clips.frames' must be positive integers"
  for key in ("flow_gaps", "render_gaps"):
    gaps = clips.get(key)
    if gaps is not None and (
      not isinstance(gaps, list) or len(gaps) != len(clips["row"]) or not all(isinstance(g, int) for g in gaps)
    ):
      return f"'clips.{key}' must be one integer per clip"
  return None
