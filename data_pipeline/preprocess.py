"""Clips -> HLQ codes -> token store. Resumable, split across processes, strict on bad clips.

Each process takes every n-th clip of the sorted clip list (`shard=(i, n)`), writes only
those, and skips clips the store already marks complete. Whoever finds every clip
complete writes the index. A clip that cannot be read (no or malformed meta.json, a
frame count that disagrees with its arrays, an invalid array) stops the run with its name,
unless skip_bad, which logs it, counts it, marks it bad in the store and moves on (the
index then leaves it out; a later run retries it).

Every run redoes complete clips whose shard files are gone; `verify` also re-reads every
complete clip of this shard (chunk checksums and the marker's digests) and redoes the
damaged ones.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from typing import Protocol

import numpy as np

from data_pipeline import clip_format
from data_pipeline.reference_codec import ReferenceCodec
from data_pipeline.store_integrity import missing_shards, verify_clip
from data_pipeline.token_store import RENDER, StoreWriter, flow_array, make_plan, render_array
from geometry.flow_reference import check_reference, relative_to_static

log = logging.getLogger(__name__)


class Codec(Protocol):
  modality: str
  patch: int
  n_codes: int
  codebook_size: int
  identity: str

  def encode(self, x): ...


class BadClipError(RuntimeError):
  """A clip that cannot be preprocessed; the message names it."""


@dataclasses.dataclass
class Summary:
  planned: int = 0  # clips in the whole store
  assigned: int = 0  # clips of this shard
  skipped_complete: int = 0
  written: int = 0
  bad: list[str] = dataclasses.field(default_factory=list)
  verified: int = 0  # complete clips re-read against their checksums and digests (verify)
  repaired: list[str] = dataclasses.field(default_factory=list)  # damaged clips found and rewritten
  truncated: int = 0  # clips longer than max_frames (their first max_frames kept)
  frames: int = 0
  seconds: float = 0.0
  index_written: bool = False
  # rgb_render: Gamma's renders (source frame -> target frame pairs) and their seconds
  render_pairs: int = 0
  render_s: float = 0.0
  render_encode_s: float = 0.0

  def as_dict(self):
    d = dataclasses.asdict(self)
    d["bad_count"] = len(self.bad)
    d["frames_per_s"] = self.frames / self.seconds if self.seconds else 0.0
    return d


def tqdm_or_none(progress: Callable | None, items: list, desc: str):
  return progress(items, desc=desc, unit="clip") if progress else items


def fit_clip(clip: clip_format.Clip, size: int) -> dict[str, np.ndarray | None]:
  """Centre-crop to a square and resize to size x size: rgb bilinear, depth/flow nearest.

  Flow vectors are scaled with the image and zeroed where flow_valid is False; non-finite
  depth (no measurement) becomes 0.
  """
  from skimage.transform import resize  # only when a clip is not already at size

  rgb, depth, flow, valid = clip.rgb, clip.depth, clip.flow, clip.flow_valid
  if depth is not None:  # clip format: 0 or non-finite = no measurement; codecs take 0
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
  if flow is not None and valid is not None:
    flow = np.where(valid[..., None], flow, 0.0).astype(np.float32)
  h, w = rgb.shape[1:3]
  if (h, w) == (size, size):
    return {"rgb": rgb, "depth": depth, "flow": flow}
  s = min(h, w)
  top, left = (h - s) // 2, (w - s) // 2
  crop = lambda a: None if a is None else a[:, top : top + s, left : left + s]
  rgb, depth, flow = crop(rgb), crop(depth), crop(flow)
  scale = size / s
  out = {"rgb": resize(rgb, (rgb.shape[0], size, size, 3), order=1, anti_aliasing=scale < 1).astype(np.float32)}
  out["depth"] = None if depth is None else fit_nearest(depth, size)
  out["flow"] = (
    None
    if flow is None
    else (
      resize(flow, (flow.shape[0], size, size, 2), order=0, anti_aliasing=False, preserve_range=True) * scale
    ).astype(np.float32)
  )
  return out


def fit_nearest(x: np.ndarray, size: int) -> np.ndarray:
  """(T, H, W) depth or labels -> (T, size, size) in their dtype: the centre square crop, then
  a nearest-neighbour resize, as fit_clip fits a clip's depth (labels must match it pixel for pixel)."""
  h, w = x.shape[1:3]
  s = min(h, w)
  top, left = (h - s) // 2, (w - s) // 2
  x = x[:, top : top + s, left : left + s]
  if s == size:
    return x
  from skimage.transform import resize

  return resize(x, (x.shape[0], size, size), order=0, anti_aliasing=False, preserve_range=True).astype(x.dtype)


def fit_flow(flow: np.ndarray, valid: np.ndarray | None, size: int) -> np.ndarray:
  """(T, H, W, 2) pixel flow -> (T, size, size, 2) as fit_clip fits a clip's flow."""
  flow = np.asarray(flow, np.float32)
  if valid is not None:
    flow = np.where(valid[..., None], flow, 0.0).astype(np.float32)
  h, w = flow.shape[1:3]
  if (h, w) == (size, size):
    return flow
  from skimage.transform import resize

  s = min(h, w)
  top, left = (h - s) // 2, (w - s) // 2
  flow = flow[:, top : top + s, left : left + s]
  return (
    resize(flow, (flow.shape[0], size, size, 2), order=0, anti_aliasing=False, preserve_range=True) * (size / s)
  ).astype(np.float32)


def gap_flows(
  clip: clip_format.Clip, frames: int, max_gap: int, size: int, reference: str = "image"
) -> dict[int, np.ndarray]:
  """{g: (frames - g, size, size, 2)} Gamma's flow over g = 1..max_gap frames, for the gaps the
  clip's geometry gives (data_pipeline.pair_flow; none for a clip without depth, poses or
  object poses, which keeps its own adjacent flow). reference "static": relative to the static
  flow (geometry.flow_reference)."""
  from data_pipeline.pair_flow import can_compute, flow_between

  out = {}
  if not can_compute(clip):
    return out
  for g in range(1, min(int(max_gap), frames - 1) + 1):
    pairs = [flow_between(clip, t, t + g) for t in range(frames - g)]
    if any(p is None for p in pairs):
      break
    flows = [relative_flow(clip, t, t + g, f, v, reference) for t, (f, v) in enumerate(pairs)]
    out[g] = fit_flow(np.stack(flows), np.stack([v for _, v in pairs]), size)
  return out


def adjacent_flow(clip: clip_format.Clip, arrays: dict, frames: int, size: int, reference: str = "image") -> np.ndarray:
  """(frames - 1, size, size, 2) the clip's own adjacent flow as fitted (reference "image"), or
  relative to the static flow where the clip's depth and poses give it."""
  if reference == "image" or clip.flow is None:
    return arrays["flow"][: frames - 1]
  valid = clip.flow_valid if clip.flow_valid is not None else np.ones(clip.flow.shape[:3], bool)
  flows = [relative_flow(clip, t, t + 1, clip.flow[t], valid[t], reference) for t in range(frames - 1)]
  return fit_flow(np.stack(flows), valid[: frames - 1], size)


def relative_flow(clip: clip_format.Clip, t0: int, t1: int, flow: np.ndarray, valid: np.ndarray, reference: str):
  """A clip-resolution flow from t0 to t1 in the store's reference (geometry.flow_reference)."""
  from data_pipeline.pair_flow import static_flow_between

  if reference == "image":
    return flow
  static = static_flow_between(clip, t0, t1)
  if static is None:  # no depth or poses: the image flow (the static flow is undefined)
    return flow
  return relative_to_static(flow, valid, *static)


def encode_frames(codec: Codec, x: np.ndarray, batch: int) -> np.ndarray:
  if x.ndim == 3:
    x = x[..., None]
  out = [np.asarray(codec.encode(x[i : i + batch])) for i in range(0, x.shape[0], batch)]
  return np.concatenate(out, 0) if out else np.zeros((0,), np.int32)


def check_codecs(codecs: Mapping[str, Codec], seq_cfg) -> None:
  problems = []
  if "rgb" not in codecs:
    problems.append("an rgb codec is required")
  for m, c in codecs.items():
    want = seq_cfg.modalities[m]
    if c.modality != m:
      problems.append(f"codec given for {m} encodes {c.modality}")
    if (c.n_codes, c.codebook_size) != (want.n_codes, want.codebook_size):
      problems.append(
        f"{m} codec has {c.n_codes} codes x {c.codebook_size}, the sequence config wants "
        f"{want.n_codes} x {want.codebook_size}"
      )
    if c.patch != seq_cfg.patch_size:
      problems.append(f"{m} codec patch {c.patch} != sequence patch_size {seq_cfg.patch_size}")
  if problems:
    raise ValueError("codecs do not fit the sequence config: " + "; ".join(problems))


def build_codecs(seq_cfg, specs: list[str]) -> dict:
  """The codecs of a store from --codec specs MODALITY=DIR | MODALITY=reference | MODALITY=none:
  a trained codec (p3sim_jax.tokenizer.load_codec), the training-free reference codec (the
  default for every modality of seq_cfg not named), or the modality left out."""
  choice = {m: "reference" for m in seq_cfg.modalities}
  for s in specs:
    if "=" not in s:
      raise ValueError(f"--codec {s!r}: expected MODALITY=DIR|reference|none")
    m, v = s.split("=", 1)
    if m not in seq_cfg.modalities:
      raise ValueError(f"--codec {s!r}: unknown modality {m!r} (config has {sorted(seq_cfg.modalities)})")
    choice[m] = v
  codecs = {}
  for m, v in choice.items():
    if v == "none":
      continue
    if v == "reference":
      spec = seq_cfg.modalities[m]
      codecs[m] = ReferenceCodec(m, spec.n_codes, spec.codebook_size, seq_cfg.patch_size)
    else:
      from p3sim_jax.tokenizer import load_codec  # JAX only when a trained codec is named

      codecs[m] = load_codec(v)
  return codecs


def encode_clip(
  clip: clip_format.Clip,
  codecs: Mapping[str, Codec],
  image_size: int,
  max_frames: int,
  batch: int,
  flow_gaps: int = 1,
  rgb_render: bool | dict = False,
  timings: dict | None = None,
  flow_reference: str = "image",
) -> tuple[dict[str, np.ndarray], int, bool]:
  """The per-clip work of every engine (this loop, data_pipeline.distributed): fit, encode.

  rgb_render: also Gamma's render of frame t into t + g for g = 1..flow_gaps, through the RGB
  codec (data_pipeline/rgb_render.py), where the clip's geometry gives it; a dict is the
  evidence rule's fields (geometry.EvidenceRule: gap_px, max_depth_jump; True: the default). timings: a dict
  that accumulates render_s / render_cpu_s (Gamma, wall / CPU), render_encode_s (the codec) and render_pairs.
  flow_reference: "image" (the paper's flow) or "static" (relative to the static flow,
  geometry.flow_reference; data.flow_reference).
  Returns ({store array: codes}, frames kept, whether the clip was truncated to max_frames).
  """
  arrays = fit_clip(clip, image_size)
  t = arrays["rgb"].shape[0]
  truncated = t > max_frames
  t = min(t, max_frames)
  codes = {"rgb": encode_frames(codecs["rgb"], arrays["rgb"][:t], batch)}
  if "depth" in codecs and arrays["depth"] is not None:
    codes["depth"] = encode_frames(codecs["depth"], arrays["depth"][:t], batch)
  if "flow" in codecs and arrays["flow"] is not None and t > 1:
    # With flow_gaps > 1 the store is built for the simulator: Gamma's flow for every gap it
    # can give, gap 1 too; the clip's own adjacent flow only where Gamma's is not available.
    gaps = gap_flows(clip, t, flow_gaps, image_size, flow_reference) if flow_gaps > 1 else {}
    if 1 not in gaps:
      gaps[1] = adjacent_flow(clip, arrays, t, image_size, flow_reference)
    for g, f in gaps.items():
      codes[flow_array(g)] = encode_frames(codecs["flow"], f, batch)
  if rgb_render and arrays["depth"] is not None and t > 1:
    from data_pipeline.rgb_render import render_codes, render_pairs

    t0, c0 = time.perf_counter(), time.process_time()
    rule = _render_rule(rgb_render)
    renders = render_pairs(clip, arrays["rgb"][:t], arrays["depth"][:t], t, flow_gaps, codecs["rgb"].patch, rule=rule)
    t1, c1 = time.perf_counter(), time.process_time()
    for g, (image, valid) in renders.items():
      codes[render_array(g)] = render_codes(image, valid, lambda x: encode_frames(codecs["rgb"], x, batch))
    if timings is not None:
      for key, value in (
        ("render_s", t1 - t0),
        ("render_cpu_s", c1 - c0),
        ("render_encode_s", time.perf_counter() - t1),
        ("render_pairs", sum(len(v) for v, _ in renders.values())),
      ):
        timings[key] = timings.get(key, 0) + value
  return codes, t, truncated


def _render_rule(rgb_render: bool | dict):
  """The evidence rule of an `rgb_render` argument: its fields (a dict), or the default."""
  from geometry import EvidenceRule

  return EvidenceRule(**rgb_render) if isinstance(rgb_render, dict) else EvidenceRule()


def store_plan(
  names: list[str],
  codecs: Mapping[str, Codec],
  seq_cfg,
  max_frames: int,
  flow_gaps: int = 1,
  rgb_render: bool = False,
  flow_reference: str = "image",
) -> dict:
  """The store's plan.json for these clips and codecs (every engine writes the same store)."""
  modalities = {
    m: {"n_codes": c.n_codes, "codebook_size": c.codebook_size, "codec": c.identity} for m, c in codecs.items()
  }
  if check_reference(flow_reference) != "image" and "flow" in modalities:
    # Part of the plan: the codes of another reference mean another flow (an image-flow
    # store's plan names none, as before the reference existed).
    modalities["flow"]["reference"] = flow_reference
  if rgb_render:
    rgb = codecs["rgb"]
    # The rule is part of the plan: a store rendered under another rule does not match.
    modalities[RENDER] = {
      "n_codes": rgb.n_codes + 1,
      "codebook_size": rgb.codebook_size,
      "codec": rgb.identity,
      "rule": _render_rule(rgb_render).as_dict(),
    }
  return make_plan(
    image_size=seq_cfg.image_size,
    patch_size=seq_cfg.patch_size,
    max_frames=max_frames,
    clip_names=names,
    flow_gaps=flow_gaps if "flow" in codecs or rgb_render else 1,
    modalities=modalities,
  )


def clip_frames(path: str) -> int:
  """A clip's frame count from meta.json, checked against rgb.npy's header (no array is read)."""
  name = os.path.basename(path)
  meta_path = os.path.join(path, clip_format.META_FILE)
  if not os.path.isfile(meta_path):
    raise BadClipError(f"clip {name!r}: no {clip_format.META_FILE} in {path!r}")
  try:
    with open(meta_path) as f:
      meta = json.load(f)
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise BadClipError(f"clip {name!r}: unreadable {clip_format.META_FILE}: {e}") from e
  if not isinstance(meta, dict):
    raise BadClipError(f"clip {name!r}: {clip_format.META_FILE} must be a JSON object, got {type(meta).__name__}")
  frames = meta.get("frames")
  if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
    raise BadClipError(f"clip {name!r}: {clip_format.META_FILE} needs 'frames' (a positive integer), got {frames!r}")
  rgb = os.path.join(path, "rgb.npy")
  try:
    shape = np.load(rgb, mmap_mode="r").shape  # reads the header only
  except (OSError, ValueError) as e:
    raise BadClipError(f"clip {name!r}: cannot read {rgb}: {e}") from e
  if not shape or shape[0] != frames:
    raise BadClipError(f"clip {name!r}: meta.json says {frames} frames, rgb.npy has shape {tuple(shape)}")
  return frames


def scan_clips(paths: list[str], skip_bad: bool) -> tuple[dict[str, int], dict[str, str]]:
  """({name: frames} of the readable clips, {name: reason} of the others); stops on the first bad
  clip unless skip_bad."""
  frames, bad = {}, {}
  for p in paths:
    name = os.path.basename(p)
    try:
      frames[name] = clip_frames(p)
    except BadClipError as e:
      if not skip_bad:
        raise
      log.warning("skipping bad clip %s: %s", name, e)
      bad[name] = str(e)
  return frames, bad


def _max_frames(paths: list[str]) -> int:
  """The longest clip's frame count (strict: the first bad clip is a BadClipError)."""
  return max(scan_clips(paths, skip_bad=False)[0].values())


def preprocess(
  clips_dir: str,
  out: str,
  codecs: Mapping[str, Codec],
  seq_cfg,
  *,
  shard: tuple[int, int] = (0, 1),
  skip_bad: bool = False,
  verify: bool = False,
  max_frames: int | None = None,
  batch: int = 16,
  progress: Callable | None = None,
  flow_gaps: int = 1,
  rgb_render: bool | dict = False,
  flow_reference: str = "image",
) -> Summary:
  """flow_gaps: G > 1 also stores flow over 2..G frames where a clip's geometry gives it.
  rgb_render: also store Gamma's rendered RGB codes over gaps 1..G (data_pipeline.rgb_render).
  flow_reference: the flow codes' reference (geometry.flow_reference; data.flow_reference)."""
  check_codecs(codecs, seq_cfg)
  i, n = shard
  if not 0 <= i < n:
    raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
  paths = clip_format.list_clip_dirs(clips_dir)
  if not paths:
    raise BadClipError(f"no clips under {clips_dir}")
  names = [os.path.basename(p) for p in paths]
  frames, bad = scan_clips(paths, skip_bad)
  if not frames:
    raise BadClipError(f"no readable clips under {clips_dir} ({len(bad)} bad: {sorted(bad)[:5]})")
  if max_frames is None:
    max_frames = max(frames.values())
  if max_frames < 1:
    raise ValueError(f"max_frames must be >= 1, got {max_frames}")
  plan = store_plan(names, codecs, seq_cfg, max_frames, flow_gaps, rgb_render, flow_reference)
  writer = StoreWriter(out, plan)
  mine = list(range(i, len(paths), n))
  summary = Summary(planned=len(paths), assigned=len(mine))
  done = writer.completed_rows() & set(mine)
  # A complete clip whose shard file is gone is redone (one listing per array, every run);
  # --verify also re-reads every complete clip against its checksums and digests.
  damaged = {r: f"shard missing for {', '.join(ms)}" for r, ms in missing_shards(writer, done).items()}
  if verify:
    for r in tqdm_or_none(progress, sorted(done - set(damaged)), f"verify shard {i}/{n}"):
      problem = verify_clip(writer, r)
      if problem:
        damaged[r] = problem
    summary.verified = len(done)
  for r, problem in sorted(damaged.items()):
    log.warning("clip %s is damaged in the store (%s): rewriting it", names[r], problem)
    writer.invalidate(r)
    summary.repaired.append(names[r])
  done -= set(damaged)
  todo = []
  for r in mine:
    if r in done:
      continue
    if names[r] in bad:
      writer.mark_bad(names[r], bad[names[r]])
      summary.bad.append(names[r])
      continue
    todo.append(r)
  summary.skipped_complete = len(done)
  t0 = time.perf_counter()
  bar = progress(total=len(todo), desc=f"preprocess shard {i}/{n}", unit="clip") if progress else None
  for r in todo:
    name = names[r]
    try:
      clip = clip_format.load_clip(paths[r])
    except Exception as e:  # a corrupt or vanished clip: its name, then stop or count
      if not skip_bad:
        raise BadClipError(f"clip {name!r} ({paths[r]}): {e}") from e
      log.warning("skipping bad clip %s: %s", name, e)
      writer.mark_bad(name, str(e))
      summary.bad.append(name)
      if bar:
        bar.update(1)
      continue
    timings: dict = {}
    codes, t, truncated = encode_clip(
      clip, codecs, seq_cfg.image_size, max_frames, batch, flow_gaps, rgb_render, timings, flow_reference
    )
    summary.render_pairs += int(timings.get("render_pairs", 0))
    summary.render_s += timings.get("render_s", 0.0)
    summary.render_encode_s += timings.get("render_encode_s", 0.0)
    summary.truncated += int(truncated)
    writer.write_clip(name, codes)
    summary.written += 1
    summary.frames += t
    if bar:
      bar.update(1)
      bar.set_postfix(frames_per_s=f"{summary.frames / (time.perf_counter() - t0):.1f}")
  if bar:
    bar.close()
  summary.seconds = time.perf_counter() - t0
  summary.index_written = writer.finalize()
  return summary
