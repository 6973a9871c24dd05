"""Diagnostics of the partial cases' undriven objects (experiments.undriven_flow; docs/results.md
§2.3.1): the flow Psi samples for the pixels of unknown motion against the truth, and the PSNR
over the undriven region when the source pixels are carried along each of five flows: Psi's
(what the simulator does, SimulatorConfig.carry_unknown), the rigid motion that best explains
Psi's flow per undriven object (geometry.object_motion: is Psi's flow noisy, or coherent and
wrong?), zero image motion, the objects still in the world (the warp's assumption), and the
clip's true motion (the carry's ceiling).
Each flow's colour is carried, as the simulator carries it, onto the simulator's own output
(whose unknown-motion pixels Psi's flow already carried), so the five differ only where their
carried pixels land.
"""

from __future__ import annotations

import numpy as np

FLOWS = ("psi", "psi_rigid", "zero", "still", "true")


def item_figures(predictor, bench, name: str) -> dict:
  """Flow errors (px, mean over the unknown-motion pixels) and carried PSNR (undriven region)
  of one partial item `name` of a SyntheticBenchmark, sample 0 of a SimulatorPredictor."""
  from geometry import geometrize, rgb_evidence
  from geometry.camera import backproject
  from geometry.object_motion import fit_object_motion
  from p3sim_jax.eval.partial_scores import masked_psnr
  from p3sim_jax.simulator.composite import carry_unknown, composited_surface, with_splat_fallback

  item = bench.load(name)
  inp = item.inputs
  source, res = predictor.partial_step(inp)
  clip, t0, t1 = bench.clip(name)
  if source.depth.shape != item.target_rgb.shape[:2]:
    raise ValueError(f"{name}: the model's resolution differs from the benchmark's; not supported here")
  unknown, gamma = ~res.flow_known, res.conditioning
  labels = [int(v) for v in np.unique(source.seg)]
  still = {**inp.motions, **{v: np.eye(4) for v in labels if v not in inp.motions}}
  render = lambda motions: geometrize(source.depth, source.K, source.pose, inp.target_pose, source.seg, motions)
  rigid = dict(still)
  world, (rows, cols) = backproject(source.depth, source.K, source.pose), np.indices(source.depth.shape)
  for v in labels:
    own = unknown & (source.seg == v) & (source.depth > 0)
    if v not in inp.motions and own.sum() >= 3:
      landed = np.stack([cols[own], rows[own]], -1) + res.flow[0][own]
      rigid[v] = fit_object_motion(world[own], landed, source.K, inp.target_pose)
  flows = dict(
    psi=res.flow[0],
    psi_rigid=render(rigid).flow.astype(np.float32),
    zero=np.zeros_like(res.flow[0]),
    still=render(still).flow.astype(np.float32),
    true=render(clip.motions(t0, t1)).flow.astype(np.float32),
  )
  region, target, cfg = item.regions["undriven"], item.target_rgb, predictor.simulator.config
  out = dict(name=name, case=name.split("/")[0], p3sim_psnr=masked_psnr(res.rgb[0], target, region))
  # What the composite shows and how far away, as PartialDynamics passes it to carry_unknown (none without colour)
  shown, shown_depth = np.zeros((1, *unknown.shape), bool), np.zeros((1, *unknown.shape))
  if cfg.renders_rgb:
    ev = rgb_evidence(gamma, predictor.simulator.vocab.patch_size, cfg.evidence_rule())
    pixels, depth = ev.pixels, gamma.depth
    if cfg.composite_fallback == "splat":
      _, pixels, depth = with_splat_fallback(ev.image, ev.pixels, gamma, source, inp.target_pose, res.known)
    shown, shown_depth = composited_surface(res.depth[:1], pixels, depth, gamma.beyond, cfg.hidden_gate_tol)
  for k, f in flows.items():
    if k != "true":
      out[f"{k}_flow_error_px"] = float(np.mean(np.linalg.norm((f - flows["true"])[unknown], axis=-1)))
    carried = carry_unknown(
      res.rgb[:1],
      source.rgb,
      source.depth,
      f[None],
      unknown,
      shown_depth,
      shown,
      cfg.composite_blend,
      cfg.rgb_gap_px,
      seam=cfg.composite_seam,
    )
    out[f"carry_{k}_psnr"] = masked_psnr(carried[0], target, region)
  return out
