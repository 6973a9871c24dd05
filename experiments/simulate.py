"""Run one P3Sim task on a synthetic clip of the matching family, or on a user's frame.

    python -m experiments.simulate --task collision --workdir runs/tiny [--out DIR]
        [--config experiments/configs/simulate.py --config.samples=4 --config.steps=3]
    python -m experiments.simulate --task deformable --workdir runs/tiny \
        --config.input.rgb=frame.png --config.input.depth=depth.npy --config.input.seg=seg.npy \
        --config.input.points='[[40, 52, 0.0, 0.0, 0.2]]'

Tasks and the clip family each uses (held-out seeds):
  nvs, scene, object, amodal   procedural world, static objects, camera moves
  rigid                        procedural world, camera static, objects move
  joint                        procedural world, both move
  collision                    MuJoCo: the thrown object's motion is given, the rest inferred
  agents                       MuJoCo: our agent's motion is given, the others' futures sampled (S)
  deformable                   MuJoCo cloth: only the grasp point's displacement is given
Writes to --out: strip.png (input, conditioning, predictions, truth), rollout.gif, meshes/
(scene, object, amodal), result.json (settings, seeds, per-step figures; the last stdout line
is its summary). Bad input fails before the model loads: an unknown label, point prompts
outside the image, a deformable given an SE(3), missing files.
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
from absl import flags

from experiments import cli

# Each task's clips: held-out case "simulate/<task>" (data_pipeline.synthetic.heldout.HELDOUT_CASES).
TASKS = ("nvs", "rigid", "joint", "deformable", "collision", "agents", "amodal", "scene", "object")
log = logging.getLogger("simulate")


def task_seed(task: str, index: int) -> int:
  from data_pipeline.synthetic.heldout import heldout_seed

  return heldout_seed(f"simulate/{task}", index)


def task_family(task: str) -> str:
  from data_pipeline.synthetic.heldout import HELDOUT_CASES

  return HELDOUT_CASES[f"simulate/{task}"].family


def task_clip(task: str, index: int, size: int, frames: int):
  """(clip, renderer_without(label) -> (rgb, depth, seg) of frame 0 without that object | None)."""
  from data_pipeline.synthetic.heldout import heldout_clip, heldout_config

  case = f"simulate/{task}"
  clip = heldout_clip(case, index, size, frames)
  if task_family(task) != "procedural":
    return clip, None

  def without(label):  # the truth behind a removed object: the same scene rendered without it
    import dataclasses

    from data_pipeline.synthetic.render import SceneRenderer
    from data_pipeline.synthetic.scene import sample_scene

    scene = sample_scene(task_seed(task, index), heldout_config(case, size, frames))
    scene = dataclasses.replace(scene, objects=[o for o in scene.objects if o.label != label])
    return SceneRenderer(scene).render(0)

  return clip, without


def _vector(text: str, n: int, what: str) -> np.ndarray:
  try:
    v = np.array([float(x) for x in str(text).split(",")])
  except ValueError as e:
    raise ValueError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from e
  if v.shape != (n,):
    raise ValueError(f"{what}: expected {n} numbers, got {text!r}")
  return v


def _load(path: str, what: str):
  if not os.path.isfile(path):
    raise ValueError(f"input.{what}: no such file {path!r}")
  if path.endswith(".npy"):
    return np.load(path, allow_pickle=False)
  from PIL import Image

  return np.asarray(Image.open(path).convert("RGB"), np.float32) / 255.0


def user_scene(inp, size: int):
  """A UserScene from config.input (validated: shapes, labels, points, deformables)."""
  from p3sim_jax.simulator import check_frame
  from p3sim_jax.simulator.partial import check_known, check_points
  from p3sim_jax.simulator.tasks import UserScene
  from p3sim_jax.simulator.types import PointPrompt

  rgb = _load(inp.rgb, "rgb")
  depth = _load(inp.depth, "depth") if inp.depth else None
  seg = _load(inp.seg, "seg").astype(np.int32) if inp.seg else None
  if inp.K:
    K = _load(inp.K, "K")
  else:
    h, w = np.shape(rgb)[:2]
    f = 0.5 * w / np.tan(np.deg2rad(float(inp.fov_deg)) / 2)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
  frame = check_frame(rgb, depth, K, np.eye(4), seg, size=size, name="input")
  try:
    known_json = json.loads(inp.known) if inp.known else {}
    points_json = json.loads(inp.points) if inp.points else []
  except json.JSONDecodeError as e:
    raise ValueError(f"input.known / input.points must be JSON: {e}") from e
  known = {int(k): np.asarray(v, np.float64).reshape(4, 4) for k, v in known_json.items()}
  deformable = tuple(int(x) for x in str(inp.deformable).split(",") if x.strip())
  known = check_known(known, frame, deformable)
  points = None
  if points_json:
    arr = np.asarray(points_json, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5:
      raise ValueError(f"input.points: a list of [x, y, dx, dy, dz], got shape {arr.shape}")
    points = check_points(PointPrompt(arr[:, :2], arr[:, 2:]), frame)
  move = np.eye(4)
  move[:3, 3] = _vector(inp.camera_move, 3, "input.camera_move")
  return UserScene(frame, known, points, int(inp.label), move, deformable)


def run_task(config, out_dir: str) -> dict:
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.simulator.build import build_simulator
  from p3sim_jax.simulator.partial import PartialDynamics
  from p3sim_jax.simulator.tasks import Context, task_record

  task = config.task
  if task not in TASKS:
    raise ValueError(f"task must be one of {TASKS}, got {task!r}")
  size = int(config.pretrain.sequence.image_size)
  t0 = time.time()
  # Input first: bad input fails before the model loads.
  if config.input.rgb:
    scene, without, clip_name, seed = user_scene(config.input, size), None, "input", None
  else:
    frames = max(int(config.frames), int(config.steps) + 1)
    scene, without = task_clip(task, int(config.index), size, frames)
    clip_name, seed = scene.name, task_seed(task, int(config.index))
  sim, ckpt = build_simulator(config, make_reference=ReferenceCodec)
  pd = PartialDynamics(sim, source_depth=bool(config.source_depth))
  os.makedirs(out_dir, exist_ok=True)
  ctx = Context(sim, pd, out_dir, int(config.seed), int(config.samples), int(config.steps), config.mesh_format)
  record = task_record(ctx, task, scene, without)
  result = {
    "task": task,
    "clip": clip_name,
    "clip_seed": seed,
    "family": task_family(task) if seed is not None else "input",
    "sample_seed": int(config.seed),
    "samples": int(config.samples),
    "checkpoint_step": ckpt,
    "workdir": os.path.abspath(config.workdir),
    "seconds": round(time.time() - t0, 2),
    "record": record,
    "settings": json.loads(config.to_json_best_effort()),
  }
  with open(os.path.join(out_dir, "result.json"), "w") as f:
    json.dump(result, f, indent=1, default=lambda o: np.asarray(o).tolist())
  return {k: v for k, v in result.items() if k not in ("settings", "record")} | {"files": record.get("files")}


def main(argv) -> None:
  del argv
  logging.getLogger().setLevel(logging.INFO)
  config = _CONFIG.value
  with config.unlocked():
    cli.set_if_given(config, "task", flags.FLAGS.task)
    cli.set_if_given(config, "workdir", flags.FLAGS.workdir)
    cli.set_if_given(config, "out", flags.FLAGS.out)
  out = config.out or os.path.join(config.workdir, f"simulate_{config.task}_{int(config.index):03d}")
  print(json.dumps(run_task(config, out), default=str))


if __name__ == "__main__":
  _CONFIG = cli.define_config("simulate")
  flags.DEFINE_string("task", None, f"One of {', '.join(TASKS)} (config: task).")
  flags.DEFINE_string("workdir", None, "Pretraining workdir (config: workdir).")
  flags.DEFINE_string("out", None, "Output folder (config: out).")
  cli.run(main)
