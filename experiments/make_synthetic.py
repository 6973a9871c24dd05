"""Generate synthetic clips in the clip format, with a progress bar and frames/s.

    python -m experiments.make_synthetic --out DIR --clips N [--size S --frames T --seed K]
        [--contact-sheet sheet.png] [--config experiments/configs/synthetic.py --config.world.max_objects=4]

Clips already on disk are skipped (writes are atomic), so an interrupted run resumes.
"""

from __future__ import annotations

import json
import os
import time

from absl import flags, logging
from tqdm import tqdm

from data_pipeline.clip_format import is_clip_dir, load_clip, save_clip
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.visualize import write_contact_sheet
from experiments import cli

_CONFIG = cli.define_config("synthetic")
_OUT = flags.DEFINE_string("out", None, "Output directory (config: out).")
_CLIPS = flags.DEFINE_integer("clips", None, "Number of clips (config: clips).")
_SIZE = flags.DEFINE_integer("size", None, "Square resolution (config: world.size).")
_FRAMES = flags.DEFINE_integer("frames", None, "Frames per clip (config: world.frames).")
_SEED = flags.DEFINE_integer("seed", None, "Seed of the first clip (config: seed).")
_SHEET = flags.DEFINE_string("contact-sheet", None, "Write a PNG contact sheet here (config: contact_sheet).")


def main(argv):
  del argv
  config = _CONFIG.value
  with config.unlocked():
    for dotted, value in [
      ("out", _OUT.value),
      ("clips", _CLIPS.value),
      ("world.size", _SIZE.value),
      ("world.frames", _FRAMES.value),
      ("seed", _SEED.value),
      ("contact_sheet", _SHEET.value),
    ]:
      cli.set_if_given(config, dotted, value)
  world = SyntheticConfig(**config.world.to_dict())
  os.makedirs(config.out, exist_ok=True)
  names = [f"synthetic_{config.seed + i:06d}" for i in range(config.clips)]
  todo = [n for n in names if not is_clip_dir(os.path.join(config.out, n))]
  logging.info("%d clips requested, %d already on disk", len(names), len(names) - len(todo))

  start, frames = time.perf_counter(), 0
  for name in tqdm(todo, desc="clips", unit="clip"):
    seed = int(name.rsplit("_", 1)[1])
    save_clip(generate_clip(seed, world, name=name), os.path.join(config.out, name))
    frames += world.frames
  elapsed = time.perf_counter() - start
  if config.contact_sheet:
    shown = [load_clip(os.path.join(config.out, n)) for n in names[: config.contact_sheet_clips]]
    write_contact_sheet(shown, config.contact_sheet)
    print(f"contact sheet: {config.contact_sheet}")
  fps = frames / elapsed if frames else 0.0
  print(
    f"generated {len(todo)} clips ({frames} frames) at {world.size}x{world.size} in {elapsed:.1f} s: {fps:.1f} frames/s"
  )
  print(json.dumps({"clips": len(todo), "frames": frames, "size": world.size, "frames_per_s": round(fps, 2)}))


if __name__ == "__main__":
  cli.run(main)
