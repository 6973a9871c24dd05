"""Real datasets -> clips (data_pipeline.clip_format), resumable.

    python -m experiments.convert --format re10k /data/RealEstate10K --out runs/re10k/clips \
        [--config.size=256 --config.frames_per_clip=8 --config.frame_stride=2] \
        [--config.depth=depth_anything:/models/da2-metric --config.flow=dis --config.poses=colmap]
    python -m experiments.convert --format {co3d,nerfstudio,video} SRC --out CLIPS
    python -m experiments.convert --format co3d SRC --out CLIPS --engine ray --workers 16 [--address auto]

Prints a summary JSON as the last line (also written to CLIPS/convert_summary.json). Then
`python -m experiments.preprocess --clips CLIPS --out STORE` (or experiments.preprocess_ray).
"""

from __future__ import annotations

import json
import logging

from absl import flags
from tqdm import tqdm

from experiments import cli

CONFIG = cli.define_config("convert")
FORMAT = flags.DEFINE_enum("format", None, ["re10k", "co3d", "nerfstudio", "video"], "source layout", required=True)
OUT = flags.DEFINE_string("out", None, "output clips directory", required=True)
ENGINE = flags.DEFINE_enum("engine", "local", ["local", "ray"], "local loop, or Ray Data (one sequence per task)")
WORKERS = flags.DEFINE_integer("workers", 2, "--engine ray: actors (each builds the estimators once)")
ADDRESS = flags.DEFINE_string("address", None, "--engine ray: cluster to join ('auto'); default: local Ray")


def main(argv):
  if len(argv) != 2:
    raise SystemExit("usage: python -m experiments.convert --format FORMAT SRC --out CLIPS")
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  from data_pipeline.convert import ClipEstimators, ConvertConfig, convert

  c = CONFIG.value
  cfg = ConvertConfig(
    size=c.size,
    frames_per_clip=c.frames_per_clip,
    frame_stride=c.frame_stride,
    skip_bad=c.skip_bad,
    max_sequences=c.max_sequences,
  )
  specs = dict(
    depth=c.depth,
    flow=c.flow,
    poses=c.poses,
    flow_source=c.flow_source,
    normalize_depth=c.normalize_depth,
    near_percentile=c.near_percentile,
  )
  kw = {"frames_dir": c.frames_dir} if FORMAT.value == "re10k" and c.frames_dir else {}
  if ENGINE.value == "ray":
    from data_pipeline.distributed.ray_convert import convert_ray

    summary = convert_ray(
      FORMAT.value, argv[1], OUT.value, cfg, specs, workers=WORKERS.value, address=ADDRESS.value, progress=tqdm, **kw
    )
  else:
    summary = convert(FORMAT.value, argv[1], OUT.value, cfg, ClipEstimators.from_specs(**specs), progress=tqdm, **kw)
  d = summary.as_dict()
  print(
    f"convert {FORMAT.value}: {d['converted']} sequences -> {d['clips']} clips ({d['frames']} frames, "
    f"{d['clips_per_s']:.2f} clips/s), {d['skipped_done']} already done, {d['bad_count']} bad, "
    f"{d['short_count']} too short for a clip"
  )
  print(json.dumps(d, sort_keys=True))


if __name__ == "__main__":
  cli.run(main)
