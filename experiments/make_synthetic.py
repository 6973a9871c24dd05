"""Generate synthetic clips in the clip format, with a progress bar and frames/s.

    python -m experiments.make_synthetic --out DIR --clips N [--size S --frames T --seed K]
        [--contact-sheet sheet.png] [--config experiments/configs/synthetic.py --config.world.max_objects=4]
        [--families procedural,collision,drop,agents,deformable]

Clips already on disk are skipped (writes are atomic), so an interrupted run resumes.
`--workers N` renders N clips at a time in separate processes (each clip depends only on
its seed, so the clips are the same for any N).
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import time

from absl import flags, logging
from tqdm import tqdm

from data_pipeline.clip_format import is_clip_dir, load_clip, save_clip
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.config import CLIP_FAMILIES
from data_pipeline.visualize import write_contact_sheet
from experiments import cli

_FLAGS = {}  # defined only when run as a program: tests import clip_names beside other entry points


def _define_flags() -> None:
  _FLAGS["config"] = cli.define_config("synthetic")
  for name, kind, help_text in (
    ("out", flags.DEFINE_string, "Output directory (config: out)."),
    ("clips", flags.DEFINE_integer, "Number of clips (config: clips)."),
    ("size", flags.DEFINE_integer, "Square resolution (config: world.size)."),
    ("frames", flags.DEFINE_integer, "Frames per clip (config: world.frames)."),
    ("seed", flags.DEFINE_integer, "Seed of the first clip (config: seed)."),
    ("contact-sheet", flags.DEFINE_string, "Write a PNG contact sheet here (config: contact_sheet)."),
    ("families", flags.DEFINE_string, "Comma list of clip families, round-robin (config: families)."),
    ("workers", flags.DEFINE_integer, "Processes rendering clips at once (config: workers; 0: one per CPU)."),
  ):
    _FLAGS[name] = kind(name, None, help_text)


def clip_names(families: str, seed: int, clips: int) -> list[tuple[str, str, int]]:
  """[(name, family, seed)] of clip i = seed + i, family i mod len(families)."""
  fams = [f.strip() for f in families.split(",") if f.strip()]
  known = CLIP_FAMILIES
  bad = [f for f in fams if f not in known]
  if bad or not fams:
    raise ValueError(f"families {families!r}: a comma list of {known}")
  out = []
  for i in range(clips):
    fam, s = fams[i % len(fams)], seed + i
    out.append((f"synthetic_{s:06d}" if fam == "procedural" else f"{fam}_{s:06d}", fam, s))
  return out


def make_clip(family: str, seed: int, world: SyntheticConfig, name: str):
  return generate_clip(seed, world, family=family, name=name)


def write_clip(task: tuple[str, str, int], world: SyntheticConfig, out: str) -> int:
  """Generate and save one clip (a worker's unit of work); returns its frame count."""
  name, family, seed = task
  save_clip(make_clip(family, seed, world, name), os.path.join(out, name))
  return world.frames


def main(argv):
  del argv
  config = _FLAGS["config"].value
  with config.unlocked():
    for dotted, value in [
      ("out", _FLAGS["out"].value),
      ("clips", _FLAGS["clips"].value),
      ("world.size", _FLAGS["size"].value),
      ("world.frames", _FLAGS["frames"].value),
      ("seed", _FLAGS["seed"].value),
      ("contact_sheet", _FLAGS["contact-sheet"].value),
      ("families", _FLAGS["families"].value),
      ("workers", _FLAGS["workers"].value),
    ]:
      cli.set_if_given(config, dotted, value)
  if isinstance(config.clips, bool) or not isinstance(config.clips, int) or config.clips < 1:
    raise SystemExit(f"error: --clips must be a positive integer, got {config.clips!r}")
  if not config.out:
    raise SystemExit("error: --out (or config.out) is required")
  workers = config.get("workers", 1)
  if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
    raise SystemExit(f"error: --workers must be an integer >= 0, got {workers!r}")
  workers = workers or os.cpu_count() or 1
  world = config.world.to_dict()
  world["patterns"] = tuple(p.strip() for p in str(world.get("patterns", "")).split(",") if p.strip())
  world = SyntheticConfig(**world)
  os.makedirs(config.out, exist_ok=True)
  plan = clip_names(config.families, config.seed, config.clips)
  names = [n for n, _, _ in plan]
  todo = [(n, f, s) for n, f, s in plan if not is_clip_dir(os.path.join(config.out, n))]
  logging.info("%d clips requested, %d already on disk", len(names), len(names) - len(todo))

  start, frames = time.perf_counter(), 0
  write = functools.partial(write_clip, world=world, out=config.out)
  if workers == 1 or len(todo) <= 1:
    for task in tqdm(todo, desc="clips", unit="clip"):
      frames += write(task)
  else:
    # spawn, not fork: the parent may hold an OpenGL context, which a forked child must not share
    with multiprocessing.get_context("spawn").Pool(min(workers, len(todo))) as pool:
      for n in tqdm(pool.imap_unordered(write, todo), total=len(todo), desc="clips", unit="clip"):
        frames += n
  elapsed = time.perf_counter() - start
  if config.contact_sheet:
    # At least one clip of every family requested.
    count = max(config.contact_sheet_clips, len({f for _, f, _ in plan}))
    shown = [load_clip(os.path.join(config.out, n)) for n in names[:count]]
    write_contact_sheet(shown, config.contact_sheet)
    print(f"contact sheet: {config.contact_sheet}")
  fps = frames / elapsed if frames else 0.0
  print(
    f"generated {len(todo)} clips ({frames} frames) at {world.size}x{world.size} in {elapsed:.1f} s: {fps:.1f} frames/s"
  )
  print(json.dumps({"clips": len(todo), "frames": frames, "size": world.size, "frames_per_s": round(fps, 2)}))


if __name__ == "__main__":
  _define_flags()
  cli.run(main)
