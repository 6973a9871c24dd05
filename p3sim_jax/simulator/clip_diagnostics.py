"""Teacher-forced diagnostics of held-out clips (experiments.diagnose): for every step pair of
every clip the step prompt exactly as Simulator.prepare builds it, the true target codes
scored by Psi in one forward pass per `config.batch` pairs, tallied per group (all,
from_source, adjacent, case:<name>) beside the copy prior, chance and the codec
(p3sim_jax/eval/diagnostics.py).

    summary = diagnose_clips(sim, ckpt_step, [(case, path)], load_clip, diagnose_config, out_dir)

writes out_dir/diagnose.json and diagnose.png and prints the tables.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import zlib

log = logging.getLogger(__name__)


def step_pairs(frames: int, source: int, targets, adjacent: bool) -> list[tuple[str, int, int]]:
  """[(group, t0, t1)]: (source, t % frames) per target (t1 != t0), then every (t, t + 1)."""
  out, seen = [], set()
  s = source % frames
  for t in targets:
    t1 = int(t) % frames
    if t1 != s and ("from_source", s, t1) not in seen:
      seen.add(("from_source", s, t1))
      out.append(("from_source", s, t1))
  if adjacent:
    out += [("adjacent", t, t + 1) for t in range(frames - 1)]
  return out


def _at_size(clip, n: int):
  """(rgb, depth, seg, K) of the clip at n x n (nearest for depth and labels, as the evaluation predictor)."""
  import numpy as np

  from p3sim_jax.eval.image_io import resize_nearest, resize_rgb, scale_intrinsics

  T, H, W, _ = clip.rgb.shape
  if H != W:
    raise ValueError(f"the simulator works on square frames, got {H}x{W}")
  if H == n:
    return clip.rgb, clip.depth, clip.seg, np.asarray(clip.K, np.float64)
  s = n / W
  rgb = np.stack([resize_rgb(x, n, n) for x in clip.rgb])
  depth = np.stack([resize_nearest(x, n, n) for x in clip.depth]).astype(np.float32)
  seg = None if clip.seg is None else np.stack([resize_nearest(x, n, n) for x in clip.seg]).astype(np.int32)
  return rgb, depth, seg, scale_intrinsics(clip.K, s, s)


def clip_steps(sim, clip, case: str, name: str, config):
  """StepInputs of one clip's pairs: (group, StepInput) each."""
  import numpy as np

  from p3sim_jax.eval.diagnostics import StepInput
  from p3sim_jax.eval.synthetic import covisibility
  from p3sim_jax.simulator import check_frame

  if clip.depth is None:
    raise ValueError(f"clip {name}: no depth (the simulator needs the source depth, the split the target's)")
  rgb, depth, seg, K = _at_size(clip, sim.image_size)
  pairs = step_pairs(clip.rgb.shape[0], int(config.pairs.source), tuple(config.pairs.targets), config.pairs.adjacent)
  out = []
  for group, t0, t1 in pairs:
    motions = clip.motions(t0, t1) if clip.object_poses is not None else None
    s0, s1 = (None, None) if seg is None else (seg[t0], seg[t1])
    cov = covisibility(K, clip.poses[t0], depth[t0], s0, clip.poses[t1], depth[t1], s1, motions)
    item = f"{case}/{name}/t{t0}-{t1}"
    src = check_frame(rgb[t0], depth[t0], K, clip.poses[t0], s0, size=sim.image_size, name=f"{item} source")
    key = (int(config.seed) * 1_000_003 + zlib.crc32(item.encode())) % (1 << 31)
    prep = sim.prepare(src, clip.poses[t1], motions, key=key)
    out.append((group, StepInput.from_prepared(prep, rgb[t1], depth[t1], np.asarray(cov), name=item)))
  return out


def diagnose_clips(sim, ckpt_step, clips, load_clip, config, out_dir: str, *, t_start: float | None = None) -> dict:
  """The diagnostics of the clips [(case, clip path)] (each read by `load_clip(path)`; one that
  fails is reported by name, never dropped): the summary; out_dir gets diagnose.json and .png.
  t_start: when the run began (the JSON's seconds)."""
  import numpy as np
  from tqdm import tqdm

  from p3sim_jax.eval.diagnostics import Tally, diagnose_steps, format_table, step_table
  from p3sim_jax.eval.diagnostics_figure import write_diagnostics_png
  from p3sim_jax.simulator.teacher_forcing import TeacherForcer

  t_start = time.time() if t_start is None else t_start
  forcer = TeacherForcer.from_sampler(sim.sampler)
  tally = Tally(sim.vocab)
  multi_case = len({c for c, _ in clips}) > 1
  items, failures, pending = [], {}, []

  def flush():
    if not pending:
      return
    diags = diagnose_steps(forcer, sim.vocab, sim.codecs, [s for _, _, s in pending])
    for (group, case, s), d in zip(pending, diags):
      for g in ("all", group) + ((f"case:{case}",) if multi_case else ()):
        tally.add(d, g)
      items.append(dict(name=s.name, group=group, case=case, table=step_table(sim.vocab, d)))
    pending.clear()

  bar = tqdm(clips, desc="diagnose", unit="clip", file=sys.stderr, dynamic_ncols=True)
  for case, path in bar:
    name = os.path.basename(os.path.normpath(path))
    try:
      steps = clip_steps(sim, load_clip(path), case, name, config)
    except Exception as e:  # reported by name and counted, never dropped silently
      failures[f"{case}/{name}"] = f"{type(e).__name__}: {e}"
      log.warning("clip %s/%s failed: %s", case, name, failures[f"{case}/{name}"])
      continue
    for group, s in steps:
      pending.append((group, case, s))
      if len(pending) >= int(config.batch):
        flush()
    bar.set_postfix(pairs=len(items) + len(pending))
  flush()
  if not items:
    raise RuntimeError(f"no step pair could be scored ({len(failures)} clips failed: {failures})")

  order = {"all": 0, "from_source": 1, "adjacent": 2}
  groups = sorted(tally.groups(), key=lambda g: (order.get(g, 3), g))
  tables = {g: tally.table(g) for g in groups}
  codecs = {m: getattr(c, "identity", repr(c)) for m, c in sim.codecs.items()}
  counts = {g: sum(g in ("all", i["group"], f"case:{i['case']}") for i in items) for g in groups}
  for g in groups:
    print(format_table(tables[g], f"\n== {g}: {counts[g]} step pairs (NLL in nats per value token)"))
  os.makedirs(out_dir, exist_ok=True)
  png = write_diagnostics_png(
    tables, os.path.join(out_dir, "diagnose.png"), f"{os.path.abspath(config.workdir)} step {ckpt_step}"
  )
  result = dict(
    workdir=os.path.abspath(config.workdir),
    checkpoint_step=ckpt_step,
    clips=os.path.abspath(config.clips),
    codecs=codecs,
    pairs=config.pairs.to_dict(),
    nll_normalisation="over the modality's codebook (the value's id range, as the sampler draws)",
    tables=tables,
    pairs_per_group=counts,
    items=items,
    failures=failures,
    png=png,
    seconds=time.time() - t_start,
  )
  tmp = os.path.join(out_dir, "diagnose.json.tmp")
  with open(tmp, "w") as f:
    json.dump(result, f, indent=1, default=lambda x: x.tolist() if isinstance(x, np.ndarray) else str(x))
  os.replace(tmp, os.path.join(out_dir, "diagnose.json"))
  summary = {
    f"{m}_{col}": tables["all"][m]["all"][col]
    for m in tables["all"]
    for col in ("tokens", "model_nll", "model_acc", "copy_nll", "copy_acc", "chance_nll", "codec_reproduce")
  }
  summary.update(
    pairs=len(items), failed_clips=len(failures), checkpoint_step=ckpt_step, out=os.path.abspath(out_dir), codecs=codecs
  )
  log.info("diagnosed %d pairs in %.1f s", len(items), time.time() - t_start)
  return summary
