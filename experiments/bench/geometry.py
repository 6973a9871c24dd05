"""Speed (and, with --accuracy, ground-truth figures) of Gamma and mu on the synthetic world.

    python -m experiments.bench.geometry [--sizes 256,512] [--repeats 7] [--accuracy]

Speed: `geometrize` with 3 moving objects, camera and objects moving (the costliest case:
every object gets its own hidden slab), and `SceneMemory.integrate` (128^3 grid per object)
over an orbiting clip with object motion: the first frame (builds the grids) and the median
of the later ones. Then Gamma from the memory against Gamma from one frame, as a rollout
calls them: after integrating frame t, `memory.geometrize` for frame t + 1's camera and the
motions t -> t + 1 (its first call after the integrate, and repeated calls), and
`geometrize` from frame t alone for the same target and motions, on the same step of the
same run; medians over the steps t >= 1 (the memory holds at least two frames). Sparse
target RGB: `geometrize(..., rgb=...)` timed alternately with the call without it (same
inputs, same run), and a second memory integrated with the frames' rgb beside the first
(integrate and memory.geometrize with colour against without, same steps). Wall and
CPU (process) seconds are both reported, with the load average: on a shared machine wall
time includes waiting for a core.

Accuracy (--accuracy): issue #3's four cases at --accuracy_size against ray-cast truth,
medians over --seeds scenes (needs the dev extra's embreex). Speed inputs come from the
synthetic world's renderer (depth and labels as a pipeline would pass them).

Last stdout line: one JSON object with keys
  geometrize_s_<size>, geometrize_cpu_s_<size>       median seconds per call
  geometrize_breakdown_s_<size>                       {surfaces, undersurfaces, render, flow}
  geometrize_rgb_s_<size>, geometrize_rgb_cpu_s_<size>   the same call with rgb (timed alternately
                                                      with geometrize_plain_s_<size>, without it)
  rgb_overhead_<size>                                 geometrize_rgb_s / geometrize_plain_s (wall)
  rgb_overhead_cpu_<size>                             the same for CPU seconds
  beyond_hidden_overhead_<size>                       geometrize with rgb and beyond_hidden / with rgb alone (wall, alternated)
  integrate_first_s_<size>, integrate_s_<size>, integrate_cpu_s_<size>   (later frames: median)
  memory_geometrize_s_<size>, memory_geometrize_cpu_s_<size>   Gamma from the memory, first
                                                      call after each integrate (median over steps)
  memory_geometrize_again_s_<size>                    the same call repeated (median)
  one_frame_geometrize_s_<size>, one_frame_geometrize_cpu_s_<size>   Gamma from frame t alone
  memory_geometrize_ratio_<size>, memory_geometrize_cpu_ratio_<size>  memory / one frame
  memory_grids_<size>                                 the grids' shapes (background first)
  integrate_rgb_s_<size>, memory_geometrize_rgb_s_<size>   the memory integrated with rgb (medians)
  memory_rgb_overhead_<size>                          memory_geometrize_rgb_s / memory_geometrize_s
  memory_colour_mb_<size>                             colour kept by the rgb memory after all frames
  load_average                                        1-minute load when the run ended
  accuracy_<case> (with --accuracy)                   medians of geometry.groundtruth.evaluate
  accuracy_static_memory / _last_frame_only           Gamma from mu (3 views) vs from the last view
"""

from __future__ import annotations

import functools
import json
import os
import time

import numpy as np
from absl import app, flags

from data_pipeline.synthetic import SyntheticConfig, sample_scene
from data_pipeline.synthetic.render import SceneRenderer
from geometry import SceneMemory, geometrize
from geometry import groundtruth as G
from geometry.camera import backproject
from geometry.conditioning import render_sparse_depth, reproject_flow
from geometry.geometrizer import GeometrizerConfig, frame_geometry
from geometry.surface import surface_meshes

_SIZES = flags.DEFINE_list("sizes", ["256", "512"], "Resolutions.")
_REPEATS = flags.DEFINE_integer("repeats", 7, "Timed calls per figure (after a warm-up).")
_FRAMES = flags.DEFINE_integer("frames", 7, "Frames integrated into the memory (>= 3).")
_RESOLUTION = flags.DEFINE_integer("resolution", 128, "SceneMemory grid resolution per object.")
_ACCURACY = flags.DEFINE_bool("accuracy", False, "Also measure the ground-truth figures.")
_ACC_SIZE = flags.DEFINE_integer("accuracy_size", 256, "Resolution of the ground-truth figures.")
_SEEDS = flags.DEFINE_integer("seeds", 6, "Scenes for the ground-truth figures.")


def _timed(fn, repeats):
  wall, cpu = [], []
  for _ in range(repeats):
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    wall.append(time.perf_counter() - w0)
    cpu.append(time.process_time() - c0)
  return float(np.median(wall)), float(np.median(cpu))


def _scene(size, frames):
  """A 3-object scene where every object moves and the camera orbits."""
  cfg = SyntheticConfig(
    size=size,
    frames=frames,
    min_objects=3,
    max_objects=3,
    static_object_prob=0.0,
    trajectory_probs=(0.0, 0.0, 0.0, 1.0, 0.0),
  )
  return sample_scene(11, cfg)


def _frames(scene):
  """(depth, seg, pose, rgb) of every frame, from the synthetic world's own renderer."""
  renderer = SceneRenderer(scene)
  out = []
  for t in range(scene.config.frames):
    rgb, depth, seg = renderer.render(t)
    out.append((depth, seg.astype(np.int32), scene.camera_poses[t], rgb))
  return out


def _timed_pair(fa, fb, repeats):
  """Medians of (wall a, cpu a, wall b, cpu b), the two called alternately."""
  rows = []
  for _ in range(repeats):
    row = []
    for fn in (fa, fb):
      w0, c0 = time.perf_counter(), time.process_time()
      fn()
      row += [time.perf_counter() - w0, time.process_time() - c0]
    rows.append(row)
  return tuple(float(v) for v in np.median(np.asarray(rows), axis=0))


def _motions(scene, t0, t1):
  out = {0: np.eye(4)}
  for label, a, b in zip(scene.labels, scene.object_poses(t0), scene.object_poses(t1)):
    out[int(label)] = b @ np.linalg.inv(a)
  return out


def bench_size(size: int, repeats: int) -> dict:
  scene = _scene(size, _FRAMES.value)
  frames = _frames(scene)
  depth, seg, pose, rgb = frames[0]
  target, motions = scene.camera_poses[2], _motions(scene, 0, 2)
  K = scene.K
  call = lambda: geometrize(depth, K, pose, target, seg, motions)
  call_rgb = lambda: geometrize(depth, K, pose, target, seg, motions, rgb=rgb)
  call()  # warm-up: GL context, shaders
  call_rgb()
  wall, cpu = _timed(call, repeats)
  plain_wall, plain_cpu, rgb_wall, rgb_cpu = _timed_pair(call, call_rgb, repeats)
  rgb_overhead = rgb_wall / plain_wall
  # What lies behind hidden space (SimulatorConfig.composite="observed"): a second render and colour pass.
  call_beyond = lambda: geometrize(depth, K, pose, target, seg, motions, rgb=rgb, beyond_hidden=True)
  call_beyond()
  pair_rgb_wall, _, beyond_wall, beyond_cpu = _timed_pair(call_rgb, call_beyond, repeats)
  cfg, valid = GeometrizerConfig(), depth > 0
  parts = {
    "surfaces": lambda: surface_meshes(backproject(depth, K, pose), valid, seg, pose[:3, 3]),
    "surfaces+undersurfaces": lambda: frame_geometry(depth, valid, seg, K, pose, motions, cfg),
  }
  objs = frame_geometry(depth, valid, seg, K, pose, motions, cfg)
  parts["render"] = lambda: render_sparse_depth(objs, motions, K, target, depth.shape)
  parts["flow"] = lambda: reproject_flow(depth, valid, seg, K, pose, target, motions)
  breakdown = {k: _timed(f, repeats)[0] for k, f in parts.items()}
  breakdown["undersurfaces"] = breakdown.pop("surfaces+undersurfaces") - breakdown["surfaces"]
  n_faces = sum(len(o.surface[1]) + len(o.undersurface[1]) for o in objs)
  print(
    f"{size}x{size} geometrize (3 moving objects + camera): {wall:.3f} s wall, {cpu:.3f} s CPU "
    f"(median of {repeats}); {n_faces} triangles; " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in breakdown.items()),
    flush=True,
  )
  print(
    f"{size}x{size} geometrize with rgb {rgb_wall:.3f} s wall, {rgb_cpu:.3f} s CPU; without {plain_wall:.3f} s "
    f"wall, {plain_cpu:.3f} s CPU (alternated, medians of {repeats}): overhead x{rgb_overhead:.3f}",
    flush=True,
  )
  print(
    f"{size}x{size} geometrize with rgb and beyond_hidden {beyond_wall:.3f} s wall, {beyond_cpu:.3f} s CPU; "
    f"with rgb alone {pair_rgb_wall:.3f} s (alternated): x{beyond_wall / pair_rgb_wall:.3f} of the call with rgb",
    flush=True,
  )

  memory = SceneMemory(resolution=_RESOLUTION.value)
  memory_rgb = SceneMemory(resolution=_RESOLUTION.value)
  rgb_rows = {"integrate": [], "memory": []}
  first, later, later_cpu = None, [], []
  rows = {k: [] for k in ("memory", "memory_cpu", "again", "one_frame", "one_frame_cpu")}
  for t, (d, s, P, image) in enumerate(frames):
    w0 = time.perf_counter()
    memory_rgb.integrate(d, K, P, s, None if t == 0 else _motions(scene, t - 1, t), rgb=image)
    if t > 0:
      rgb_rows["integrate"].append(time.perf_counter() - w0)
    w0, c0 = time.perf_counter(), time.process_time()
    memory.integrate(d, K, P, s, None if t == 0 else _motions(scene, t - 1, t))
    w, c = time.perf_counter() - w0, time.process_time() - c0
    if t == 0:
      first = w
    else:
      later.append(w)
      later_cpu.append(c)
    if t == 0 or t + 1 == len(frames):
      continue
    step_target, step_motions = scene.camera_poses[t + 1], _motions(scene, t, t + 1)
    w0, c0 = time.perf_counter(), time.process_time()
    memory.geometrize(step_target, step_motions)  # what a rollout step pays after its integrate
    rows["memory"].append(time.perf_counter() - w0)
    rows["memory_cpu"].append(time.process_time() - c0)
    w0 = time.perf_counter()
    memory_rgb.geometrize(step_target, step_motions)
    rgb_rows["memory"].append(time.perf_counter() - w0)
    again = functools.partial(memory.geometrize, step_target, step_motions)
    rows["again"].append(_timed(again, repeats)[0])
    one_wall, one_cpu = _timed(functools.partial(geometrize, d, K, P, step_target, s, step_motions), repeats)
    rows["one_frame"].append(one_wall)
    rows["one_frame_cpu"].append(one_cpu)
  grids = {l: memory.hidden_volume(l).shape for l in memory.labels}
  med = {k: float(np.median(v)) for k, v in rows.items()}
  ratio, ratio_cpu = med["memory"] / med["one_frame"], med["memory_cpu"] / med["one_frame_cpu"]
  rgb_med = {k: float(np.median(v)) for k, v in rgb_rows.items()}
  colour_mb = sum(v.nbytes for v in memory_rgb._views if v is not None) / 2**20
  print(
    f"{size}x{size} SceneMemory.integrate ({len(grids)} grids, longest side {_RESOLUTION.value}): first frame "
    f"{first:.3f} s, later frames {np.median(later):.3f} s wall, {np.median(later_cpu):.3f} s CPU "
    f"(median of {len(later)})",
    flush=True,
  )
  print(
    f"{size}x{size} memory.geometrize (first call after integrate) {med['memory']:.3f} s wall, "
    f"{med['memory_cpu']:.3f} s CPU, repeated {med['again']:.3f} s; one-frame geometrize "
    f"{med['one_frame']:.3f} s wall, {med['one_frame_cpu']:.3f} s CPU; ratio {ratio:.2f} wall, "
    f"{ratio_cpu:.2f} CPU (medians over {len(rows['memory'])} steps)",
    flush=True,
  )
  print(
    f"{size}x{size} with rgb: integrate {rgb_med['integrate']:.3f} s, memory.geometrize {rgb_med['memory']:.3f} s "
    f"(x{rgb_med['memory'] / med['memory']:.3f} the memory without rgb); colour kept: {colour_mb:.1f} MiB "
    f"for {len(frames)} frames",
    flush=True,
  )
  return {
    f"geometrize_s_{size}": round(wall, 4),
    f"geometrize_cpu_s_{size}": round(cpu, 4),
    f"geometrize_breakdown_s_{size}": {k: round(v, 4) for k, v in breakdown.items()},
    f"integrate_first_s_{size}": round(first, 4),
    f"integrate_s_{size}": round(float(np.median(later)), 4),
    f"integrate_cpu_s_{size}": round(float(np.median(later_cpu)), 4),
    f"memory_geometrize_s_{size}": round(med["memory"], 4),
    f"memory_geometrize_cpu_s_{size}": round(med["memory_cpu"], 4),
    f"memory_geometrize_again_s_{size}": round(med["again"], 4),
    f"one_frame_geometrize_s_{size}": round(med["one_frame"], 4),
    f"one_frame_geometrize_cpu_s_{size}": round(med["one_frame_cpu"], 4),
    f"memory_geometrize_ratio_{size}": round(ratio, 3),
    f"memory_geometrize_cpu_ratio_{size}": round(ratio_cpu, 3),
    f"memory_grids_{size}": [list(g) for g in grids.values()],
    f"geometrize_plain_s_{size}": round(plain_wall, 4),
    f"geometrize_rgb_s_{size}": round(rgb_wall, 4),
    f"geometrize_rgb_cpu_s_{size}": round(rgb_cpu, 4),
    f"rgb_overhead_{size}": round(rgb_overhead, 3),
    f"rgb_overhead_cpu_{size}": round(rgb_cpu / plain_cpu, 3),
    f"beyond_hidden_overhead_{size}": round(beyond_wall / pair_rgb_wall, 3),
    f"integrate_rgb_s_{size}": round(rgb_med["integrate"], 4),
    f"memory_geometrize_rgb_s_{size}": round(rgb_med["memory"], 4),
    f"memory_rgb_overhead_{size}": round(rgb_med["memory"] / med["memory"], 3),
    f"memory_colour_mb_{size}": round(colour_mb, 2),
  }


def accuracy(size: int, seeds: int) -> dict:
  rows = {case: [] for case in G.CASES}
  for seed in range(seeds):
    scene = sample_scene(seed, SyntheticConfig(size=size, frames=5))
    for case in G.CASES:
      s = G.scenario(scene, case, 0, 4)
      cond = geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions)
      r = G.evaluate(cond, s.gt)
      with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(cond.depth - s.gt.target_depth) / s.gt.target_depth
      ok = cond.depth_valid & s.gt.covisible
      r["depth_rel_err_p99_on_true_positives"] = float(np.percentile(rel[ok], 99)) if ok.any() else 0.0
      rows[case].append(r)
  out = {}
  for case, rs in rows.items():
    med = {k: float(np.median([r[k] for r in rs])) for k in rs[0]}
    med["precision_min"] = float(min(r["precision"] for r in rs))
    med["recall_min"] = float(min(r["recall"] for r in rs))
    med["flow_max_err_px_max"] = float(max(r["flow_max_err_px"] for r in rs))
    out[f"accuracy_{case}"] = {k: float(f"{v:.4g}") for k, v in med.items()}
    print(
      f"{size}x{size} {case:8s} precision {med['precision']:.4f} (min {med['precision_min']:.4f}) "
      f"recall {med['recall']:.4f} (min {med['recall_min']:.4f}) depth rel err median "
      f"{med['depth_rel_err_median']:.2e} p99 {med['depth_rel_err_p99']:.2e} "
      f"flow max err {med['flow_max_err_px_max']:.2e} px coverage {med['flow_coverage']:.4f}",
      flush=True,
    )
  return out


def memory_accuracy(size: int, seeds: int) -> dict:
  """Gamma from the memory of frames 0, 2, 4 (static scene) for target frame 3, against
  truth where covisible means seen by any of those frames; and the single last frame."""
  rows = {"memory": [], "last_frame_only": []}
  for seed in range(seeds):
    scene = sample_scene(seed, SyntheticConfig(size=size, frames=5))
    world = scene.world_meshes(0)
    views = [scene.camera_poses[t] for t in (0, 2, 4)]
    memory, last = SceneMemory(), None
    for P in views:
      gt = G.GroundTruth.build(world, world, scene.K, P, P, (size, size))
      memory.integrate(gt.source_depth, scene.K, P, np.maximum(gt.source_seg, 0))
      last = gt
    target = scene.camera_poses[3]
    truth = G.GroundTruth.build(world, world, scene.K, views[-1], target, (size, size), other_source_poses=views)
    rows["memory"].append(G.evaluate(memory.geometrize(target), truth))
    single = geometrize(last.source_depth, scene.K, views[-1], target, np.maximum(last.source_seg, 0))
    rows["last_frame_only"].append(G.evaluate(single, truth))
  out = {}
  for name, rs in rows.items():
    med = {
      k: float(f"{float(np.median([r[k] for r in rs])):.4g}")
      for k in ("precision", "recall", "depth_rel_err_median", "depth_rel_err_p99")
    }
    med["precision_min"] = float(f"{min(r['precision'] for r in rs):.4g}")
    out[f"accuracy_static_{name}"] = med
    print(
      f"{size}x{size} static NVS from frames 0,2,4 ({name}): precision {med['precision']:.4f} "
      f"(min {med['precision_min']:.4f}) recall {med['recall']:.4f}",
      flush=True,
    )
  return out


def main(argv):
  del argv
  result = {}
  for size in map(int, _SIZES.value):
    result.update(bench_size(size, _REPEATS.value))
  if _ACCURACY.value:
    result.update(accuracy(_ACC_SIZE.value, _SEEDS.value))
    result.update(memory_accuracy(_ACC_SIZE.value, _SEEDS.value))
  result["load_average"] = round(os.getloadavg()[0], 2)
  print(json.dumps(result))


if __name__ == "__main__":
  app.run(main)
