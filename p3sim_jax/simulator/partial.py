"""Partial dynamics (main text, "Flexible inference pathways", unknown or partial dynamics):

    D_1 ~ Psi(I_0, [D_0,] F^sparse, D_1^sparse),   then   I_1 ~ Psi(I_0, [D_0,] F, D_1)

The user knows the motion of only part of the scene: an SE(3) for some labels (`known`),
and/or a few point displacements (`PointPrompt`: a source pixel and its 3D displacement,
e.g. the contact points of a grasp). Everything else (the objects a push sets moving, the
rest of a cloth, other agents) has unknown motion. Gamma gives flow and sparse target depth
only where motion is known (a label missing from `known` is unknown, docs/design.md §3); Psi
then samples, in this order, the flow of every other patch (an *output*: where the model
thinks the rest moves), the missing target depth, and every target RGB patch.

    pd = PartialDynamics(simulator)
    out = pd.step(src, target_pose, known={0: I, 3: M}, points=PointPrompt(xy, d), key=0, num_samples=4)
    out.flow (S, H, W, 2) decoded (exact where given), out.seg (S, H, W) labels moved by it,
    out.flow_known / out.prompt.flow_evidence: where motion was given (pixels / patches)
    outs = pd.step_many([PartialItem(src_a, pose_a, known_a, key=1), PartialItem(src_b, pose_b, key=2)])

A batch of B steps (`step_many`) samples every item's prompt in one sampler call and runs each
codec once per modality, with the Simulator's own pieces (key split, codecs, batch padding,
decoded fields); item i gets what `step` gives it with the same key.

A point prompt fixes the flow of its 16x16 patch: the patch's pixels whose motion Gamma
does not know take the point's 3D displacement (the patch moves locally with the contact),
the others keep Gamma's flow. It adds no depth patch: the moved pixels rarely cover a whole
target patch. The known-dynamics pathway (Simulator.step, Rollout) is untouched.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence

import jax
import numpy as np

from geometry import Conditioning, rgb_evidence, validation
from geometry.conditioning import HIT_SURFACE
from geometry.rgb_evidence import close_gaps, nearest_fill
from p3sim_jax.sampling.keys import as_key
from p3sim_jax.sequence import Segment, build_prompt
from p3sim_jax.simulator.composite import carry_unknown, composited_surface, covisible_composite, with_splat_fallback
from p3sim_jax.simulator.fill import fill_decoded, median_smoothed, snap_static
from p3sim_jax.simulator.frame import Frame, check_frame, compose_motions
from p3sim_jax.simulator.prompt import SlotLayout
from p3sim_jax.simulator.simulator import Simulator, check_observation, check_rendered_rgb, split_step_key
from p3sim_jax.simulator.types import Observation, PartialItem, PartialPrompt, PartialStepResult, PointPrompt


def check_points(points: PointPrompt | None, source: Frame) -> PointPrompt | None:
  if points is None:
    return None
  px = np.asarray(points.pixels, np.float64)
  disp = np.asarray(points.displacements, np.float64)
  if px.ndim != 2 or px.shape[1] != 2 or disp.shape != (len(px), 3):
    raise ValueError(f"point prompts: pixels (N, 2) and displacements (N, 3), got {px.shape} and {disp.shape}")
  if not (np.all(np.isfinite(px)) and np.all(np.isfinite(disp))):
    raise ValueError("point prompts: pixels and displacements must be finite")
  h, w = source.size
  outside = (px[:, 0] < 0) | (px[:, 0] > w - 1) | (px[:, 1] < 0) | (px[:, 1] > h - 1)
  if outside.any():
    raise ValueError(f"point prompts {np.nonzero(outside)[0].tolist()} lie outside the {w}x{h} image: {px[outside]}")
  r, c = np.round(px[:, 1]).astype(int), np.round(px[:, 0]).astype(int)
  if np.any(source.depth[r, c] <= 0):
    raise ValueError(f"point prompts {np.nonzero(source.depth[r, c] <= 0)[0].tolist()} have no source depth")
  return PointPrompt(px, disp)


def check_known(known, source: Frame, deformable=()) -> dict[int, np.ndarray]:
  """The known motions: validated SE(3)s of labels present in the source; background static unless given."""
  known = validation.check_motions(known if known is not None else {}, "known")
  deformable = {int(d) for d in deformable}
  labels = set() if source.seg is None else {int(v) for v in np.unique(source.seg)}
  for label in known:
    if label in deformable:
      raise ValueError(f"label {label} is deformable: it has no single SE(3) (give point displacements instead)")
    if label != 0 and label not in labels:
      raise ValueError(f"known motion for label {label}, which is not in the source labels {sorted(labels)}")
  known.setdefault(0, np.eye(4))
  return known


def point_flow(source: Frame, target_pose: np.ndarray, cond: Conditioning, points: PointPrompt | None, patch: int):
  """(flow (H, W, 2), flow_known (H, W) bool, point_patches (G, G) bool): Gamma's flow plus the points'."""
  flow, known = cond.flow.copy(), cond.flow_valid.copy()
  g = source.size[0] // patch
  patches = np.zeros((g, g), bool)
  if points is None:
    return flow, known, patches
  inv_k = np.linalg.inv(source.K)
  for (x, y), d in zip(points.pixels, points.displacements):
    pr, pc = int(round(y)) // patch, int(round(x)) // patch
    patches[pr, pc] = True
    rows, cols = np.mgrid[pr * patch : (pr + 1) * patch, pc * patch : (pc + 1) * patch]
    take = ~cond.flow_valid[rows, cols] & (source.depth[rows, cols] > 0)
    rows, cols = rows[take], cols[take]
    cam = np.stack([cols, rows, np.ones_like(rows)], -1) @ inv_k.T * source.depth[rows, cols][:, None]
    world = cam @ source.pose[:3, :3].T + source.pose[:3, 3] + d
    tcam = (world - target_pose[:3, 3]) @ target_pose[:3, :3]
    uv = tcam @ source.K.T
    ok = tcam[:, 2] > 1e-6
    xy = uv[:, :2] / np.where(ok, uv[:, 2], 1.0)[:, None]
    flow[rows[ok], cols[ok]] = (xy[ok] - np.stack([cols[ok], rows[ok]], -1)).astype(np.float32)
    known[rows[ok], cols[ok]] = True
  return flow, known, patches


def splat_labels(seg: np.ndarray, depth: np.ndarray, flow: np.ndarray, gap_px: int = 0) -> np.ndarray:
  """(H, W) target labels: each source pixel moved by its flow (nearest), nearest depth wins;
  holes 0. gap_px > 0: cracks up to 2 * gap_px wide between landed pixels (neighbouring
  patches' decoded flows part) take the nearest landed label (geometry.rgb_evidence.close_gaps)."""
  h, w = seg.shape
  rows, cols = np.mgrid[0:h, 0:w]
  x = np.round(cols + flow[..., 0]).astype(np.int64)
  y = np.round(rows + flow[..., 1]).astype(np.int64)
  ok = (x >= 0) & (x < w) & (y >= 0) & (y < h) & (depth > 0)
  order = np.argsort(-depth[ok], kind="stable")  # far first, near overwrites
  out = np.zeros((h, w), np.int32)
  out[y[ok][order], x[ok][order]] = seg[ok][order]
  if gap_px and ok.any():
    landed = np.zeros((h, w), bool)
    landed[y[ok], x[ok]] = True
    crack = close_gaps(landed, gap_px) & ~landed
    out[crack] = nearest_fill(out, landed)[crack]
  return out


def partial_prompt(
  vocab,
  rng,
  layout,
  *,
  rgb,
  depth,
  flow,
  flow_ev,
  depth_sparse,
  depth_ev,
  sample_flow: bool,
  context_keep=None,
  rgb_sparse=None,
  rgb_ev=None,
):
  """Evidence I_src, [D_src] (context_keep patches), F (flow_ev), [I_tgt^sp (rgb_ev)], D_tgt^sp
  (depth_ev); queries F (rest), D_tgt (rest), I_tgt (all, or the patches rgb_ev lacks)."""
  p = vocab.num_patches
  perm = lambda: rng.permutation(p)
  ctx, tgt = layout.context, layout.target
  shown = None if context_keep is None or np.all(context_keep) else np.asarray(context_keep, bool)
  evidence = [Segment("rgb", ctx, rgb, order=perm(), keep=shown)]
  if depth is not None:
    evidence.append(Segment("depth", ctx, depth, order=perm(), keep=shown))
  flow_q = ~flow_ev if sample_flow else np.zeros_like(flow_ev)
  depth_q = ~depth_ev
  if flow_ev.any():
    evidence.append(Segment("flow", tgt, flow, order=perm(), keep=flow_ev))
  rgb_ev = np.zeros((vocab.grid, vocab.grid), bool) if rgb_sparse is None else np.asarray(rgb_ev, bool)
  if rgb_ev.any():
    evidence.append(Segment("rgb", tgt, rgb_sparse, order=perm(), keep=rgb_ev))
  if depth_ev.any():
    evidence.append(Segment("depth", tgt, depth_sparse, order=perm(), keep=depth_ev))
  queries = [Segment(m, tgt, order=perm(), keep=k) for m, k in (("flow", flow_q), ("depth", depth_q)) if k.any()]
  rgb_q = ~rgb_ev
  if rgb_q.any():
    queries.append(Segment("rgb", tgt, order=perm(), keep=None if rgb_q.all() else rgb_q))
  counts = {
    "rgb_context": p if shown is None else int(shown.sum()),
    "depth_context": 0 if depth is None else (p if shown is None else int(shown.sum())),
    "flow": int(flow_ev.sum()),
    "depth_sparse": int(depth_ev.sum()),
    "flow_query": int(flow_q.sum()),
    "depth_query": int(depth_q.sum()),
    "rgb_sparse": int(rgb_ev.sum()),
    "rgb_query": int(rgb_q.sum()),
  }
  prompt = build_prompt(vocab, evidence, queries)
  return PartialPrompt(prompt, layout, flow_ev, depth_ev, flow_q, depth_q, counts, rgb_ev)


class PartialDynamics:
  """The partial-dynamics pathway on a Simulator's sampler, vocabulary and codecs."""

  def __init__(self, simulator: Simulator, *, source_depth: bool = True, sample_flow: bool = True):
    if "flow" not in simulator.codecs:
      raise ValueError("partial dynamics needs a flow codec (the simulator was built with use_flow=False)")
    self.sim = simulator
    self.source_depth = source_depth  # prompt D_0 (the paper's partial pathway omits it; our training sees it)
    self.sample_flow = sample_flow

  def step(
    self,
    source: Frame,
    target_pose,
    known=None,
    points=None,
    *,
    deformable=(),
    key=0,
    num_samples=1,
    context_keep=None,
    conditioning: Conditioning | None = None,
    sample_flow: bool | None = None,
    observation: Observation | None = None,
  ) -> PartialStepResult:
    """One partial-dynamics step (module docstring). known: {label: SE(3)} of the labels whose
    motion is given (background static unless given); points: PointPrompt; deformable: labels
    that have no SE(3) (an error if given one). context_keep: (G, G) bool, the source patches
    shown (default all; amodal completion hides the removed object's). conditioning: Gamma's
    output when the caller made it. sample_flow: query the flow of the other patches (default:
    the instance's). observation: the observed frame composite_fallback="splat" splats, with the
    known motions since (default: the source; a rollout's later sources are predictions)."""
    item = PartialItem(
      source,
      target_pose,
      known,
      points,
      key,
      tuple(deformable),
      context_keep,
      conditioning,
      sample_flow,
      observation,
    )
    return self.step_many([item], num_samples=num_samples)[0]

  def _check_item(self, item: PartialItem):
    sim = self.sim
    if not isinstance(item, PartialItem):
      raise ValueError(f"items must be PartialItems, got {type(item).__name__}")
    source = item.source
    if not isinstance(source, Frame):
      raise ValueError(f"source must be a Frame (Simulator.frame builds one), got {type(source).__name__}")
    source = check_frame(source.rgb, source.depth, source.K, source.pose, source.seg, size=sim.image_size)
    target_pose = validation.check_se3("target_pose", item.target_pose)
    known = check_known(item.known, source, item.deformable)
    points = check_points(item.points, source)
    g = sim.vocab.grid
    keep = item.context_keep
    if keep is not None and (np.shape(keep) != (g, g) or np.asarray(keep).dtype != bool):
      raise ValueError(f"context_keep must be a ({g}, {g}) bool patch mask, got {np.shape(keep)}")
    cond = item.conditioning
    if cond is not None and cond.depth.shape != source.size:
      raise ValueError(f"conditioning is {cond.depth.shape}, the source frame {source.size}")
    if cond is not None:
      check_rendered_rgb(sim.config, cond)
    observation = check_observation(item.observation, source, known, sim.image_size)
    return source, target_pose, known, points, observation, as_key(item.key)

  def _check_items(self, items: Sequence[PartialItem]) -> list:
    if not items:
      raise ValueError("no items to step")
    out = []
    for i, item in enumerate(items):
      try:
        out.append(self._check_item(item))
      except (ValueError, TypeError) as e:
        if len(items) == 1:
          raise
        raise (TypeError if isinstance(e, TypeError) else ValueError)(f"item {i} of the batch: {e}") from e
    return out

  def step_many(
    self, items: Sequence[PartialItem], *, num_samples: int = 1, pad_to: int | None = None
  ) -> list[PartialStepResult]:
    """`step` for B items at once: one sampler call for all B * num_samples rows, each codec
    once per modality. Item i's PartialStepResult equals `step` of it with the same key.
    pad_to: as Simulator.step_many (a shorter batch reuses the compiled shapes of a full one)."""
    sim, vocab, cfg = self.sim, self.sim.vocab, self.sim.config
    num_samples = int(num_samples)
    items = list(items)
    checked = self._check_items(items)
    b = len(items)
    padded = sim.padded_batch(b, num_samples, pad_to)
    layout = SlotLayout.for_step(vocab, False)
    patch, g = vocab.patch_size, vocab.grid
    evidence = cfg.rgb_evidence == "geometry"

    geo = []  # per item: (cond, flow, flow_known, flow_ev, depth_ev, rgb evidence, seconds)
    for item, (source, target_pose, known, points, *_) in zip(items, checked):
      t0 = time.perf_counter()
      cond = item.conditioning if item.conditioning is not None else sim.condition(source, target_pose, known)
      flow, flow_known, point_patches = point_flow(source, target_pose, cond, points, patch)
      flow_ev = flow_known.reshape(g, patch, g, patch).all(axis=(1, 3)) | point_patches
      check_rendered_rgb(cfg, cond)
      # Gamma renders colour only where motion is known (labels in `known`), as it does depth.
      ev = rgb_evidence(cond, patch, cfg.evidence_rule()) if cfg.renders_rgb else None
      geo.append((cond, flow, flow_known, flow_ev, cond.patch_valid(patch, "depth"), ev, time.perf_counter() - t0))

    t0 = time.perf_counter()
    rgbs = sim.encode_many(
      "rgb",
      [np.stack([s.rgb] + ([ev.image] if evidence else [])) for (s, *_), (*_, ev, _) in zip(checked, geo)],
      padded * (1 + int(evidence)),
    )
    depths = sim.encode_many(
      "depth", [np.stack([s.depth, c.depth])[..., None] for (s, *_), (c, *_) in zip(checked, geo)], padded * 2
    )
    flows = sim.encode_many(
      "flow",
      [sim.flow_for_codes(s, tp, flow, known)[None] for (s, tp, *_), (_, flow, known, *_) in zip(checked, geo)],
      padded,
    )
    encode_s = time.perf_counter() - t0

    prompts, keys = [], []
    for item, (*_, key), (_, _, _, flow_ev, depth_ev, ev, _), rgb_codes, depth_codes, flow_codes in zip(
      items, checked, geo, rgbs, depths, flows
    ):
      rng, sample_key = split_step_key(key)
      prompts.append(
        partial_prompt(
          vocab,
          rng,
          layout,
          rgb=rgb_codes[0],
          depth=depth_codes[0] if self.source_depth else None,
          flow=flow_codes[0],
          flow_ev=flow_ev,
          depth_sparse=depth_codes[1],
          depth_ev=depth_ev,
          sample_flow=self.sample_flow if item.sample_flow is None else bool(item.sample_flow),
          context_keep=item.context_keep,
          rgb_sparse=rgb_codes[1] if evidence else None,
          rgb_ev=ev.patches if evidence else None,
        )
      )
      keys.append(sample_key)
    parts, sample_s = sim.sample_batch([pp.prompt for pp in prompts], keys, num_samples=num_samples, padded=padded)

    t0 = time.perf_counter()
    tgt, rows = layout.target, padded * num_samples
    rgb_grids, depth_grids, flow_grids = ([r.code_grid(vocab, m, tgt) for r in parts] for m in ("rgb", "depth", "flow"))
    plain, slots = [pp.prompt for pp in prompts], [tgt] * len(parts)
    rgbs = sim.decode_rgb(rgb_grids, parts, plain, slots, rows)
    depths = sim.decode_many("depth", [np.maximum(d, 0) for d in depth_grids], rows)
    # Flow patches neither given nor drawn decode from code 0; fill_decoded zeroes them below.
    present_flow = [np.maximum(f, 0) for f in flow_grids]
    if cfg.flow_readout == "mean":
      flows = sim.decode_mean("flow", present_flow, parts, plain, slots, rows)
    else:
      flows = sim.decode_many("flow", present_flow, rows)
    decode_s = time.perf_counter() - t0

    @functools.cache
    def zero_flow_codes(shape):  # (G, G, n): the flow codec's codes of a zero field of this size
      return sim.encode("flow", np.zeros((1, *shape, 2), np.float32))[0]

    outs = []
    for (source, target_pose, known, points, obs, _), pp, part, geo_i, rgb, depth, dgrid, pred_flow, fgrid in zip(
      checked, prompts, parts, geo, rgbs, depths, depth_grids, flows, flow_grids
    ):
      cond, flow, flow_known, _, _, ev, geometry_s = geo_i
      depth = fill_decoded(depth, dgrid, patch, cond.depth[..., None], cond.depth_valid)[..., 0]  # exact where given
      depth = median_smoothed(depth, cond.depth_valid, cfg.depth_median_px)
      if cfg.flow_static_snap:  # with flow_reference "static", zero codes are "still in the world"
        pred_flow = snap_static(pred_flow, fgrid, zero_flow_codes(flow.shape[:2]), patch)
      pred_flow = sim.flow_from_codes(source, target_pose, pred_flow)
      pred_flow = fill_decoded(pred_flow, fgrid, patch, flow, flow_known)
      image, pixels, shown_depth = (ev.image, ev.pixels, cond.depth) if ev is not None else (None, None, None)
      if cfg.composite_fallback == "splat":
        image, pixels, shown_depth = with_splat_fallback(image, pixels, cond, obs.frame, target_pose, obs.motions)
      if cfg.composite != "none":
        rgb = covisible_composite(
          rgb, depth, image, pixels, cond.beyond, cfg.composite_blend, cfg.hidden_gate_tol, cfg.composite_seam
        )
      if cfg.carry_unknown:  # against every surface the composite shows (depth 0: none known)
        shown, shown_depth = composited_surface(depth, pixels, shown_depth, cond.beyond, cfg.hidden_gate_tol)
        rgb = carry_unknown(
          rgb,
          source.rgb,
          source.depth,
          pred_flow,
          ~flow_known,
          shown_depth,
          shown,
          cfg.composite_blend,
          cfg.rgb_gap_px,
          seam=cfg.composite_seam,
        )
      seg = None
      if source.seg is not None:
        seg = np.stack([splat_labels(source.seg, source.depth, f, cfg.rgb_gap_px) for f in pred_flow])
        hit = (cond.hit_kind == HIT_SURFACE) & (cond.hit_label >= 0)
        seg[:, hit] = cond.hit_label[hit]
      t = dict(geometry=geometry_s, encode=encode_s, sample=sample_s, decode=decode_s, batch=b)
      outs.append(
        PartialStepResult(rgb, depth, pred_flow, seg, flow_known, cond, pp, known, points, target_pose, part, t)
      )
    return outs

  def rollout(self, first: Frame, target_poses, known_per_step, points_per_step=None, *, deformable=(), key=0):
    """Chained steps, each from the previous prediction (sample 0); returns the step results."""
    base = jax.random.key(key) if isinstance(key, int) else key
    points_per_step = points_per_step or [None] * len(target_poses)
    if not len(target_poses) == len(known_per_step) == len(points_per_step):
      raise ValueError("target_poses, known_per_step and points_per_step must have one entry per step")
    frame, outs, since_first = first, [], None  # the known motions, first frame -> latest
    for i, (pose, known, pts) in enumerate(zip(target_poses, known_per_step, points_per_step)):
      observation = Observation(first, compose_motions(since_first, check_known(known, first, deformable)))
      out = self.step(
        frame, pose, known, pts, deformable=deformable, key=jax.random.fold_in(base, i), observation=observation
      )
      since_first = observation.motions
      outs.append(out)
      frame = out.frame(0, first.K)
    return outs
