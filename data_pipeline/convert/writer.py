"""Sequences -> clips on disk: windowing, per-clip estimation, normalisation, atomic writes, resume.

Streaming: a sequence's frames are decoded one window at a time (`frames_per_clip` frames
after taking every `frame_stride`-th), turned into a clip and written; only that window is
ever in memory. A trailing window shorter than `frames_per_clip` is dropped; a sequence too
short for a single clip is named in the summary (`short`) and not marked done.

All or nothing per sequence: when a frame or row of a sequence turns out bad, the clips
already written for it are removed, the sequence is named in the summary (or the run stops,
without skip_bad), and a marker `.converted/<sequence>.json` is written only after every
clip of a sequence is in place, so a rerun skips finished sequences and redoes the rest.
The marker records the settings that shape the clips (`CLIP_SETTINGS` and the format): a
rerun with other settings into the same folder is an error naming the setting, never a
silent skip of sequences whose clips were made differently.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from data_pipeline.clip_format import Clip, ClipFormatError, save_clip
from data_pipeline.convert.frames import ConvertError, LazyFrame, RawFrame, SourceSequence, fit_frame
from data_pipeline.estimators import ClipEstimators, complete_clip

log = logging.getLogger(__name__)
MARKERS = ".converted"
SUMMARY = "convert_summary.json"
CLIP_SETTINGS = ("size", "frames_per_clip", "frame_stride")  # ConvertConfig fields the clips depend on


@dataclasses.dataclass(frozen=True)
class ConvertConfig:
  size: int = 256  # training resolution (square)
  frames_per_clip: int = 8  # 0: the whole sequence is one clip
  frame_stride: int = 1  # keep every n-th source frame
  skip_bad: bool = False  # name and count bad sequences instead of stopping
  max_sequences: int = 0  # 0 = all

  def __post_init__(self):
    if self.size < 16 or self.size % 16:
      raise ValueError(f"size must be a positive multiple of 16, got {self.size}")
    if self.frames_per_clip < 0 or self.frames_per_clip == 1:
      raise ValueError(f"frames_per_clip must be 0 (whole sequence) or >= 2, got {self.frames_per_clip}")
    if self.frame_stride < 1:
      raise ValueError(f"frame_stride must be >= 1, got {self.frame_stride}")


class ShortSequence(ConvertError):
  """A sequence with too few frames for one clip: reported, not marked done, not bad input."""


@dataclasses.dataclass
class ConvertSummary:
  format: str = ""
  sequences: int = 0
  converted: int = 0
  skipped_done: int = 0
  clips: int = 0
  frames: int = 0
  bad: dict[str, str] = dataclasses.field(default_factory=dict)  # sequence -> reason
  short: dict[str, str] = dataclasses.field(default_factory=dict)  # sequence -> why it gave no clip
  seconds: float = 0.0

  def as_dict(self) -> dict:
    d = dataclasses.asdict(self)
    d["bad_count"] = len(self.bad)
    d["short_count"] = len(self.short)
    d["clips_per_s"] = self.clips / self.seconds if self.seconds else 0.0
    return d


def windows(
  frames: Iterable[LazyFrame], frames_per_clip: int, stride: int
) -> Iterator[list[tuple[LazyFrame, RawFrame]]]:
  """Consecutive windows of loaded frames; frames skipped by the stride are never decoded."""
  window: list[tuple[LazyFrame, RawFrame]] = []
  for k, ref in enumerate(frames):
    if k % stride:
      continue
    window.append((ref, ref.load()))
    if frames_per_clip and len(window) == frames_per_clip:
      yield window
      window = []
  if not frames_per_clip and len(window) >= 2:
    yield window


def assemble_clip(window: list[tuple[LazyFrame, RawFrame]], size: int, name: str, meta: dict) -> Clip:
  """Fit every frame to size x size on the first frame's K and stack them into a Clip."""
  first = fit_frame(window[0][1], size)
  fitted = [first] + [fit_frame(raw, size, first.K) for _, raw in window[1:]]
  has = lambda field: [getattr(f, field) is not None for f in fitted]  # noqa: E731
  for field in ("pose", "depth", "mask"):
    if any(has(field)) and not all(has(field)):
      missing = [window[i][1].source for i, ok in enumerate(has(field)) if not ok]
      raise ConvertError(f"sequence {meta.get('sequence')!r}: {field} missing for {missing[:3]} but given for others")
  poses = np.stack([f.pose for f in fitted]) if fitted[0].pose is not None else None
  depth = np.stack([f.depth for f in fitted]).astype(np.float32) if fitted[0].depth is not None else None
  seg = np.stack([f.mask for f in fitted]).astype(np.int32) if fitted[0].mask is not None else None
  clip_meta = dict(
    meta,
    name=name,
    source="real",
    source_frames=[ref.index for ref, _ in window],
    source_files=[raw.source for _, raw in window],
    **{k: [ref.info.get(k) for ref, _ in window] for k in sorted(window[0][0].info)},
  )
  return Clip(
    rgb=np.stack([f.rgb for f in fitted]).astype(np.float32),
    K=first.K,
    poses=poses,  # may be None here: the pose estimator fills it
    depth=depth,
    seg=seg,
    meta=clip_meta,
  )


class ClipWriter:
  """Writes the clips of sequences under `out`, with the estimators that fill missing fields."""

  def __init__(self, out: str, cfg: ConvertConfig, estimators: ClipEstimators, fmt: str):
    self.out, self.cfg, self.est, self.fmt = os.path.abspath(out), cfg, estimators, fmt
    os.makedirs(os.path.join(self.out, MARKERS), exist_ok=True)

  def _marker(self, seq: str) -> str:
    return os.path.join(self.out, MARKERS, f"{seq}.json")

  def settings(self) -> dict:
    return {"format": self.fmt, **{k: getattr(self.cfg, k) for k in CLIP_SETTINGS}}

  def is_done(self, seq: str) -> bool:
    """Whether `seq` was converted; ConvertError if it was, with other settings."""
    path = self._marker(seq)
    if not os.path.isfile(path):
      return False
    try:
      with open(path) as f:
        made_with = json.load(f).get("settings")
    except (OSError, ValueError) as e:
      raise ConvertError(f"{path}: unreadable marker of a converted sequence: {e}") from e
    if not isinstance(made_with, dict):
      raise ConvertError(f"{path}: the marker does not record the settings its clips were made with")
    for k, v in self.settings().items():
      if made_with.get(k) != v:
        raise ConvertError(
          f"{self.out}: sequence {seq!r} was converted with {k}={made_with.get(k)!r}, this run has {k}={v!r} "
          f"(convert into another folder, or remove {path} and its clips)"
        )
    return True

  def write_sequence(self, seq: SourceSequence) -> dict[str, int]:
    """Write every clip of `seq` ({name: frames}); on any error remove them again and re-raise.
    ShortSequence when the sequence is too short for one clip (nothing written, no marker)."""
    written: dict[str, int] = {}
    seen = itertools.count()  # source frames iterated (next(seen) afterwards: their number)
    frames = (ref for ref, _ in zip(seq.frames(), seen))
    try:
      for w, window in enumerate(windows(frames, self.cfg.frames_per_clip, self.cfg.frame_stride)):
        name = f"{seq.name}_{w:04d}"
        clip = assemble_clip(window, self.cfg.size, name, dict(seq.meta, dataset=self.fmt, sequence=seq.name))
        clip = complete_clip(clip, self.est)
        save_clip(clip, os.path.join(self.out, name))
        written[name] = clip.num_frames
    except BaseException:
      for name in written:
        shutil.rmtree(os.path.join(self.out, name), ignore_errors=True)
      raise
    if not written:
      need = max(self.cfg.frames_per_clip, 2)
      raise ShortSequence(f"{next(seen)} frames (frame_stride {self.cfg.frame_stride}) give no clip of {need} frames")
    _write_json(self._marker(seq.name), {"sequence": seq.name, "clips": written, "settings": self.settings()})
    return written

  def run(self, sequences: Iterable[SourceSequence], progress: Callable | None = None) -> ConvertSummary:
    summary = ConvertSummary(format=self.fmt)
    t0 = time.perf_counter()
    bar = progress(desc=f"convert {self.fmt}", unit="seq") if progress else None
    for seq in sequences:
      if self.cfg.max_sequences and summary.sequences >= self.cfg.max_sequences:
        break
      summary.sequences += 1
      if self.is_done(seq.name):
        summary.skipped_done += 1
      else:
        try:
          clips = self.write_sequence(seq)
        except ShortSequence as e:
          log.warning("sequence %s gives no clip: %s", seq.name, e)
          summary.short[seq.name] = str(e)
        except (ConvertError, ClipFormatError, ValueError) as e:
          if not self.cfg.skip_bad:
            raise ConvertError(f"sequence {seq.name!r}: {e}") from e
          log.warning("bad sequence %s: %s", seq.name, e)
          summary.bad[seq.name] = str(e)
        else:
          summary.converted += 1
          summary.clips += len(clips)
          summary.frames += sum(clips.values())
      if bar is not None:
        bar.update(1)
        el = time.perf_counter() - t0
        bar.set_postfix(clips=summary.clips, bad=len(summary.bad), clips_per_s=f"{summary.clips / el:.2f}")
    if bar is not None:
      bar.close()
    summary.seconds = time.perf_counter() - t0
    _write_json(os.path.join(self.out, SUMMARY), summary.as_dict())
    return summary


def _write_json(path: str, obj) -> None:
  """Write-then-rename, so a reader never sees half a file."""
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=os.path.dirname(path))
  with os.fdopen(fd, "w") as f:
    json.dump(obj, f, indent=1, sort_keys=True)
  os.replace(tmp, path)
