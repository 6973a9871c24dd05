"""Real datasets into the clip format (`data_pipeline.clip_format`), one module per layout.

    from data_pipeline.convert import convert, ConvertConfig
    summary = convert("re10k", SRC, OUT, ConvertConfig(size=256, frames_per_clip=8), estimators)

Formats: `re10k` (RealEstate10K camera files + frames), `co3d` (CO3D v2), `nerfstudio`
(transforms.json: DL3DV, ScanNet++, ...), `video` (a video file or image folder, with a
poses file or none). Each converter fixes the axes to OpenCV world-from-camera, resizes and
centre-crops to the training size with K updated, streams frame by frame, and names the
file and line of a bad row (`ConvertError`). Missing depth / flow / poses come from
`data_pipeline.estimators`.
"""

from __future__ import annotations

from collections.abc import Callable

from data_pipeline.convert import co3d, nerfstudio, re10k, video
from data_pipeline.convert.frames import ConvertError, LazyFrame, RawFrame, SourceSequence
from data_pipeline.convert.writer import ClipWriter, ConvertConfig, ConvertSummary
from data_pipeline.estimators import ClipEstimators

FORMATS: dict[str, Callable] = {
  "re10k": re10k.sequences,
  "co3d": co3d.sequences,
  "nerfstudio": nerfstudio.sequences,
  "video": video.sequences,
}


def convert(
  fmt: str,
  src: str,
  out: str,
  cfg: ConvertConfig | None = None,
  estimators: ClipEstimators | None = None,
  progress: Callable | None = None,
  **source_kw,
) -> ConvertSummary:
  """Convert every sequence of SRC (layout `fmt`) into clips under OUT; resumable."""
  if fmt not in FORMATS:
    raise ValueError(f"unknown format {fmt!r} (known: {sorted(FORMATS)})")
  cfg = cfg or ConvertConfig()
  estimators = estimators or ClipEstimators()
  writer = ClipWriter(out, cfg, estimators, fmt)
  return writer.run(FORMATS[fmt](src, **source_kw), progress=progress)


__all__ = [
  "FORMATS",
  "ClipEstimators",
  "ClipWriter",
  "ConvertConfig",
  "ConvertError",
  "ConvertSummary",
  "LazyFrame",
  "RawFrame",
  "SourceSequence",
  "convert",
]
