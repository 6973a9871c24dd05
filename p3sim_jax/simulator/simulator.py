"""The P3Sim simulator: Gamma's conditioning -> HLQ codes -> a prompt -> Psi samples -> frames.

    sim = Simulator(sampler, vocab, {"rgb": c_rgb, "depth": c_depth, "flow": c_flow}, SimulatorConfig())
    out = sim.step(source_frame, target_pose, motions, key=0)        # one step, Gamma from the frame
    out = sim.step(source_frame, target_pose, motions, key=0, num_samples=8)   # 8 futures
    run = sim.start(first_frame); run.step(pose_1, motions_1); run.step(pose_2, motions_2)  # rollout.py
    outs = sim.step_many([StepItem(frame_a, pose_a, key=1), StepItem(frame_b, pose_b, key=2)])  # one sampler call

A batch of B steps (`step_many`) samples every item's prompt in one sampler call (rows split
over the mesh's batch axes) and runs each codec once per modality over the whole batch; item
i gets what `step` gives it with the same key (the same draws; floats to rounding).

A step (see prompt.py for the exact token layout):
  1. Gamma: flow F_{src->tgt}, sparse target depth D^sparse and their per-patch validity
     (rgb_evidence="geometry": also the source pixels rendered into the target, I^sparse).
  2. The codecs encode I_src, D_src, F (valid patches), [I^sparse (valid patches)], D^sparse
     (valid patches).
  3. Psi samples the missing target-depth patches, then every target RGB patch not given.
  4. The codecs decode the drawn codes; target labels come from the moved geometry
     (composite="covisible": Gamma's rendered pixels replace Psi's where it sees, composite.py).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence

import jax
import numpy as np

from geometry import Conditioning, geometrize, rgb_evidence, validation
from geometry.flow_reference import absolute_from_static, relative_to_static, static_flow
from p3sim_jax.parallel import batch_shards
from p3sim_jax.sampling import Sampler, SampleResult
from p3sim_jax.sampling.keys import as_key
from p3sim_jax.sequence import Vocabulary
from p3sim_jax.simulator.composite import covisible_composite, with_splat_fallback
from p3sim_jax.simulator.config import SimulatorConfig
from p3sim_jax.simulator.fill import fill_decoded, median_smoothed
from p3sim_jax.simulator.frame import Frame, check_frame, check_motions
from p3sim_jax.simulator.labels import target_labels
from p3sim_jax.simulator.prompt import SlotLayout, step_prompt
from p3sim_jax.simulator.readout import mean_latents
from p3sim_jax.simulator.rollout import Rollout
from p3sim_jax.simulator.types import Observation, PreparedStep, StepItem, StepResult

log = logging.getLogger(__name__)
CODEC_FIELDS = ("modality", "patch", "n_codes", "codebook_size", "encode", "decode")


def check_rendered_rgb(config: SimulatorConfig, cond: Conditioning) -> None:
  """A conditioning must carry Gamma's RGB when the config's evidence or composite uses it."""
  if config.renders_rgb and cond.rgb is None:
    raise ValueError(
      f"rgb_evidence={config.rgb_evidence!r} / composite={config.composite!r} need a conditioning "
      "with Gamma's rendered RGB (geometrize(..., rgb=...) or a SceneMemory integrated with rgb)"
    )
  if config.beyond_hidden and cond.beyond is None:
    raise ValueError(
      f"composite={config.composite!r} needs a conditioning with what lies behind hidden space "
      "(geometrize(..., beyond_hidden=True) or SceneMemory.geometrize(..., beyond_hidden=True))"
    )


def check_observation(obs: Observation | None, source: Frame, motions, size: int) -> Observation:
  """A step's checked Observation (StepItem / PartialItem.observation): None is the source
  frame with the step's motions."""
  if obs is None:
    return Observation(source, motions)
  if not isinstance(obs, Observation) or not isinstance(obs.frame, Frame):
    raise ValueError(f"observation must be an Observation of a Frame, got {type(obs).__name__}")
  f = obs.frame
  frame = check_frame(f.rgb, f.depth, f.K, f.pose, f.seg, size=size, name="observation")
  return Observation(frame, check_motions(obs.motions, "observation motions"))


def check_codecs(codecs: Mapping, vocab: Vocabulary, need: tuple[str, ...]) -> dict:
  out = {}
  for m in need:
    c = codecs.get(m)
    if c is None:
      raise ValueError(f"the simulator needs a {m} codec (got codecs for {sorted(codecs)})")
    missing = [f for f in CODEC_FIELDS if not hasattr(c, f)]
    if missing:
      raise ValueError(f"{m} codec {c!r} lacks {missing} (the codec protocol of p3sim_jax.tokenizer)")
    spec = vocab.specs.get(m)
    if spec is None:
      raise ValueError(f"the vocabulary {vocab!r} has no {m} tokens")
    got = (c.modality, int(c.patch), int(c.n_codes), int(c.codebook_size))
    want = (m, vocab.patch_size, spec.n_codes, spec.codebook_size)
    if got != want:
      raise ValueError(
        f"{m} codec does not fit the vocabulary: (modality, patch, n_codes, codebook_size) "
        f"is {got}, the model's sequence config wants {want}"
      )
    out[m] = c
  return out


def split_step_key(key: jax.Array) -> tuple[np.random.Generator, jax.Array]:
  """(the generator of the prompt's patch orders, the sampling key) of a step's PRNG key: the
  same key gives the same prompt and the same samples, in every pathway."""
  order_key, sample_key = jax.random.split(key)
  return np.random.default_rng(np.asarray(jax.random.key_data(order_key)).astype(np.uint32)), sample_key


def _pad_frames(x: np.ndarray, n: int) -> np.ndarray:
  return x if len(x) >= n else np.concatenate([x, np.zeros((n - len(x),) + x.shape[1:], x.dtype)])


def _item_rows(result: SampleResult, item: int, num_samples: int) -> SampleResult:
  """The rows of one prompt of a batched sampler call, trimmed as a one-prompt call returns them."""
  rows = slice(item * num_samples, (item + 1) * num_samples)
  m, n = int(result.num_values[rows].max()), int(result.lengths[rows].max())
  cut = lambda a: None if a is None else a[rows, :m]
  return dataclasses.replace(
    result,
    tokens=result.tokens[rows, :n],
    lengths=result.lengths[rows],
    values=cut(result.values),
    codes=cut(result.codes),
    logprobs=cut(result.logprobs),
    num_values=result.num_values[rows],
    prompt_index=np.zeros(num_samples, np.int32),
    sample_index=result.sample_index[rows],
    logits=cut(result.logits),
    logit_starts=cut(result.logit_starts),
  )


class Simulator:
  """Psi + Gamma + codecs; stateless per step (multi-step state lives in `Rollout`)."""

  def __init__(self, sampler: Sampler, vocab: Vocabulary, codecs: Mapping, config: SimulatorConfig | None = None):
    self.config = config or SimulatorConfig()
    self.vocab = vocab
    self.sampler = sampler
    if sampler.cfg.vocab_size < vocab.vocab_size or sampler.cfg.num_token_types < vocab.num_token_types:
      raise ValueError(
        f"Psi (vocab {sampler.cfg.vocab_size}, {sampler.cfg.num_token_types} types) does not "
        f"cover the vocabulary {vocab!r}"
      )
    need = ("rgb", "depth") + (("flow",) if self.config.use_flow else ())
    self.codecs = check_codecs(codecs, vocab, need)
    for modality, readout in (("rgb", self.config.rgb_readout), ("flow", self.config.flow_readout)):
      codec = self.codecs.get(modality)
      if readout == "mean" and not (hasattr(codec, "codebook") and hasattr(codec, "decode_latents")):
        raise ValueError(
          f"{modality}_readout='mean' needs a {modality} codec with a latent code book (codebook, "
          f"decode_latents: p3sim_jax.tokenizer.Codec), got {codec!r}"
        )

  @classmethod
  def from_model(
    cls, model, vocab: Vocabulary, codecs: Mapping, config: SimulatorConfig | None = None, **sampler_kw
  ) -> Simulator:
    config = config or SimulatorConfig()
    kw = dict(length_bucket=config.length_bucket, step_bucket=config.step_bucket, prefill_chunk=config.prefill_chunk)
    kw.update(sampler_kw)
    return cls(Sampler.from_model(model, **kw), vocab, codecs, config)

  @property
  def image_size(self) -> int:
    return self.vocab.image_size

  # ---------------------------------------------------------------- pieces
  def frame(self, rgb, depth, K, pose, seg=None, name: str = "source") -> Frame:
    return check_frame(rgb, depth, K, pose, seg, size=self.image_size, name=name)

  def condition(self, source: Frame, target_pose, motions=None) -> Conditioning:
    """Gamma from one frame (geometry.geometrize); with the source's colour rendered into the
    target when the config's RGB evidence or composite needs it."""
    return geometrize(
      source.depth,
      source.K,
      source.pose,
      target_pose,
      seg=source.seg,
      motions=motions,
      config=self.config.geometrizer,
      rgb=source.rgb if self.config.renders_rgb else None,
      beyond_hidden=self.config.beyond_hidden,
    )

  def flow_for_codes(self, source: Frame, target_pose, flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 2) image flow -> the field the flow codes hold (config.flow_reference: the image flow
    itself, or relative to the source's static flow; geometry.flow_reference)."""
    if self.config.flow_reference == "image":
      return flow
    return relative_to_static(flow, valid, *static_flow(source.depth, source.K, source.pose, target_pose))

  def flow_from_codes(self, source: Frame, target_pose, decoded: np.ndarray) -> np.ndarray:
    """(S, H, W, 2) decoded flow codes -> image flow (the inverse of flow_for_codes)."""
    if self.config.flow_reference == "image":
      return decoded
    return absolute_from_static(decoded, *static_flow(source.depth, source.K, source.pose, target_pose))

  def encode(self, modality: str, x: np.ndarray) -> np.ndarray:
    """(N, H, W, C) frames -> (N, G, G, n) int32 codes of the modality's codec."""
    return np.asarray(self.codecs[modality].encode(np.asarray(x, np.float32)), np.int32)

  def decode(self, modality: str, codes: np.ndarray) -> np.ndarray:
    """(N, G, G, n) codes -> (N, H, W, C) float32 values of the modality's codec."""
    return np.asarray(self.codecs[modality].decode(np.asarray(codes, np.int32)), np.float32)

  def encode_many(self, modality: str, stacks: Sequence[np.ndarray], min_frames: int = 0) -> list[np.ndarray]:
    """Per item (n_i, H, W, C) frames -> per item (n_i, G, G, n) codes, in one codec call of
    at least `min_frames` frames (zero frames pad it: a padded batch keeps the full one's shape)."""
    codes = self.encode(modality, _pad_frames(np.concatenate(stacks), min_frames))
    return np.split(codes, np.cumsum([len(s) for s in stacks]))[: len(stacks)]

  def decode_many(self, modality: str, grids: Sequence[np.ndarray], min_frames: int = 0) -> list[np.ndarray]:
    """`decode` of per item code grids in one codec call of at least `min_frames` frames."""
    values = self.decode(modality, _pad_frames(np.concatenate(grids), min_frames))
    return np.split(values, np.cumsum([len(g) for g in grids]))[: len(grids)]

  def decode_rgb(self, grids: Sequence, parts: Sequence, prompts: Sequence, slots: Sequence[int], min_frames=0):
    """Per item (num_samples, H, W, 3) target RGB in [0, 1] from its code grid (SampleResult.
    code_grid of its target slot), SampleResult, prompt and slot, by the config's rgb_readout
    (readout.py), in one codec call of at least `min_frames` frames."""
    if any(np.any(g < 0) for g in grids):
      raise RuntimeError("the sampler left target RGB patches unanswered")  # every patch is queried
    if self.config.rgb_readout == "mean":
      rgbs = self.decode_mean("rgb", grids, parts, prompts, slots, min_frames)
    else:
      rgbs = self.decode_many("rgb", grids, min_frames)
    return [np.clip(x, 0, 1).astype(np.float32) for x in rgbs]

  def decode_mean(self, modality, grids, parts, prompts, slots, min_frames=0) -> list:
    """Per item (num_samples, H, W, C): the modality's codec decoding each drawn position's
    expected latent and each given one's code (readout.py), in one call of >= min_frames."""
    codec = self.codecs[modality]
    lat = [
      mean_latents(self.vocab, p, r, g, codec.codebook, modality, s) for g, r, p, s in zip(grids, parts, prompts, slots)
    ]
    values = codec.decode_latents(_pad_frames(np.concatenate(lat), min_frames))
    return np.split(np.asarray(values, np.float32), np.cumsum([len(x) for x in lat]))[: len(lat)]

  def batch_prompts(self, items: int, num_samples: int = 1) -> int:
    """Prompts a batch of `items` steps is padded to: the fewest whose rows divide the
    sampler mesh's batch shards (data x fsdp), so they split over it; one item is never padded."""
    mesh = self.sampler.mesh
    if mesh is None or items <= 1:
      return items
    shards = batch_shards(mesh)
    b = items
    while (b * num_samples) % shards:
      b += 1
    return b if b <= max(items, shards) else items  # no b <= shards fits: leave the rows replicated

  def padded_batch(self, items: int, num_samples: int, pad_to: int | None = None) -> int:
    """Prompts a batch of `items` steps is sampled as: at least `pad_to`, then `batch_prompts`."""
    if num_samples < 1:
      raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    if pad_to is not None and int(pad_to) < items:
      raise ValueError(f"pad_to {pad_to} is smaller than the batch ({items} items)")
    return self.batch_prompts(max(items, int(pad_to or 0)), num_samples)

  def sample_batch(self, prompts: Sequence, keys: Sequence, *, num_samples: int, padded: int) -> tuple[list, float]:
    """(per prompt SampleResult, seconds): one sampler call for every prompt's num_samples rows,
    the batch padded to `padded` prompts by repeating the last (their rows dropped); prompt i
    with keys[i] draws what a one-prompt call with that key draws."""
    b = len(prompts)
    prompts = list(prompts) + [prompts[-1]] * (padded - b)
    keys = list(keys) + [keys[-1]] * (padded - b)
    t0 = time.perf_counter()
    result = self.sampler.sample(
      prompts, keys, self.config.sampling(), num_samples=num_samples, return_logits=self.config.needs_logits
    )
    seconds = time.perf_counter() - t0
    return [_item_rows(result, i, num_samples) for i in range(b)], seconds

  # ------------------------------------------------------------------ step
  def prepare(
    self,
    source: Frame,
    target_pose,
    motions=None,
    *,
    key=0,
    anchor_rgb: np.ndarray | None = None,
    conditioning: Conditioning | None = None,
  ) -> PreparedStep:
    """Everything of `step` before sampling: Gamma, the codecs and the step's prompt.

    The same arguments as `step` give the same prompt (patch orders from `key`), so
    teacher-forced diagnostics (p3sim_jax.eval.diagnostics) score exactly what `step` samples.
    """
    [prep] = self.prepare_many([StepItem(source, target_pose, motions, key, anchor_rgb, conditioning)])
    return prep

  def _check_item(self, i: int, item: StepItem):
    if not isinstance(item, StepItem):
      raise ValueError(f"item {i} must be a StepItem, got {type(item).__name__}")
    source = item.source
    if not isinstance(source, Frame):
      raise ValueError(f"source must be a Frame (Simulator.frame builds one), got {type(source).__name__}")
    source = check_frame(source.rgb, source.depth, source.K, source.pose, source.seg, size=self.image_size)
    target_pose = validation.check_se3("target_pose", item.target_pose)
    motions = check_motions(item.motions)
    anchor_rgb = item.anchor_rgb
    if anchor_rgb is not None:
      anchor_rgb = check_frame(anchor_rgb, source.depth, source.K, source.pose, size=self.image_size, name="anchor").rgb
    SlotLayout.for_step(self.vocab, anchor_rgb is not None)  # an anchor needs a third slot
    cond = item.conditioning
    if cond is not None and cond.depth.shape != source.size:
      raise ValueError(f"conditioning is {cond.depth.shape}, the source frame {source.size}")
    if cond is not None:
      check_rendered_rgb(self.config, cond)
    obs = check_observation(item.observation, source, motions, self.image_size)
    return source, target_pose, motions, anchor_rgb, cond, as_key(item.key), obs

  def _check_items(self, items: Sequence[StepItem]) -> list:
    if not items:
      raise ValueError("no items to step")
    out = []
    for i, item in enumerate(items):
      try:
        out.append(self._check_item(i, item))
      except (ValueError, TypeError) as e:
        if len(items) == 1:
          raise
        raise (TypeError if isinstance(e, TypeError) else ValueError)(f"item {i} of the batch: {e}") from e
    return out

  def prepare_many(self, items: Sequence[StepItem], *, pad_to: int = 0) -> list[PreparedStep]:
    """`prepare` for a batch: Gamma per item, then each codec once over all items' frames
    (padded to the frames of `pad_to` items, so a shorter batch reuses the codecs' shapes)."""
    cfg, vocab = self.config, self.vocab
    checked = self._check_items(items)
    rows = max(len(items), int(pad_to))
    conds, geometry_s = [], []
    for source, target_pose, motions, _, cond, *_ in checked:
      t0 = time.perf_counter()
      conds.append(cond if cond is not None else self.condition(source, target_pose, motions))
      geometry_s.append(time.perf_counter() - t0)

    t0 = time.perf_counter()
    # Per item: [anchor,] source[, Gamma's render of the source into the target].
    evidence = cfg.rgb_evidence == "geometry"
    renders = [rgb_evidence(c, vocab.patch_size, cfg.evidence_rule()) if cfg.renders_rgb else None for c in conds]
    rgb_frames = [
      np.stack(([] if a is None else [a]) + [s.rgb] + ([ev.image] if evidence else []))
      for (s, _, _, a, *_), ev in zip(checked, renders)
    ]
    rgbs = self.encode_many("rgb", rgb_frames, rows * (1 + int(evidence)))
    depth_frames = 1 + int(cfg.use_sparse_depth)
    depths = self.encode_many(
      "depth",
      [np.stack([s.depth] + [c.depth] * (depth_frames - 1))[..., None] for (s, *_), c in zip(checked, conds)],
      rows * depth_frames,
    )
    flows = (
      self.encode_many(
        "flow",
        [self.flow_for_codes(s, tp, c.flow, c.flow_valid)[None] for (s, tp, *_), c in zip(checked, conds)],
        rows,
      )
      if cfg.use_flow
      else [None] * len(items)
    )
    encode_s = time.perf_counter() - t0

    out, patch = [], vocab.patch_size
    per_item = zip(checked, conds, renders, rgbs, depths, flows, geometry_s)
    for (source, target_pose, motions, anchor_rgb, _, key, observation), cond, ev, *codes, g_s in per_item:
      rgb_codes, depth_codes, flow_codes = codes
      rng, sample_key = split_step_key(key)
      sp = step_prompt(
        vocab,
        rng,
        SlotLayout.for_step(vocab, anchor_rgb is not None),
        rgb_context=rgb_codes[-2] if evidence else rgb_codes[-1],
        depth_context=depth_codes[0],
        depth_sparse=depth_codes[1] if cfg.use_sparse_depth else None,
        depth_valid=cond.patch_valid(patch, "depth"),
        flow=None if flow_codes is None else flow_codes[0],
        flow_valid=cond.patch_valid(patch, "flow"),
        rgb_anchor=rgb_codes[0] if anchor_rgb is not None else None,
        sample_depth=cfg.sample_depth,
        rgb_sparse=rgb_codes[-1] if evidence else None,
        rgb_valid=ev.patches if evidence else None,
      )
      timings = dict(geometry=g_s, encode=encode_s)
      out.append(PreparedStep(source, target_pose, motions, cond, sp, sample_key, timings, ev, observation))
    return out

  def step(
    self,
    source: Frame,
    target_pose,
    motions=None,
    *,
    key=0,
    num_samples: int = 1,
    anchor_rgb: np.ndarray | None = None,
    conditioning: Conditioning | None = None,
  ) -> StepResult:
    """Predict the target frame from `source` moved by the camera (`target_pose`) and `motions`.

    source: a Frame (use `frame(...)` / check_frame to build one from arrays). motions:
    None (static scene) or {label: 4x4 world-frame SE(3), source -> target}; labels missing
    from it have unknown motion. key: int or PRNG key; the same key gives the same patch
    orders and the same samples. anchor_rgb: (H, W, 3) first frame of a rollout (slot 0).
    conditioning: Gamma's output when the caller has it (e.g. from the scene memory).
    """
    item = StepItem(source, target_pose, motions, key, anchor_rgb, conditioning)
    return self.step_many([item], num_samples=num_samples)[0]

  def step_many(self, items: Sequence[StepItem], *, num_samples: int = 1, pad_to: int | None = None) -> list:
    """`step` for B items at once: one sampler call for all B * num_samples rows, each codec
    once per modality. Item i's StepResult equals `step` of it with the same key.

    pad_to: pad the batch to this many prompts (repeating the last; their rows are dropped),
    so a shorter last batch reuses the compiled shapes of the full ones. Either way it is
    padded to `batch_prompts` (rows that split over the sampler's mesh).
    """
    cfg, vocab = self.config, self.vocab
    num_samples = int(num_samples)
    items = list(items)
    b = len(items)
    padded = self.padded_batch(b, num_samples, pad_to)
    preps = self.prepare_many(items, pad_to=padded)
    parts, sample_s = self.sample_batch(
      [p.prompt.prompt for p in preps], [p.sample_key for p in preps], num_samples=num_samples, padded=padded
    )

    t0 = time.perf_counter()
    targets = [p.prompt.layout.target for p in preps]
    rgb_grids = [r.code_grid(vocab, "rgb", t) for r, t in zip(parts, targets)]
    depth_grids = [r.code_grid(vocab, "depth", t) for r, t in zip(parts, targets)]
    rgbs = self.decode_rgb(rgb_grids, parts, [p.prompt.prompt for p in preps], targets, padded * num_samples)
    depths = self.decode_many("depth", [np.maximum(g, 0) for g in depth_grids], padded * num_samples)
    decode_s = time.perf_counter() - t0

    outs, patch = [], vocab.patch_size
    for prep, part, rgb_grid, depth_grid, rgb, depth in zip(preps, parts, rgb_grids, depth_grids, rgbs, depths):
      cond, t = prep.conditioning, dict(prep.timings, sample=sample_s, decode=decode_s)
      paste = cfg.paste_evidence_depth and cfg.use_sparse_depth
      given = (cond.depth[..., None], cond.depth_valid) if paste else (None, None)
      depth = fill_decoded(depth, depth_grid, patch, *given)[..., 0]
      depth = median_smoothed(depth, given[1], cfg.depth_median_px)
      if cfg.composite != "none":
        image, pixels = prep.rgb_evidence.image, prep.rgb_evidence.pixels
        if cfg.composite_fallback == "splat":
          obs = prep.observation
          image, pixels, _ = with_splat_fallback(image, pixels, cond, obs.frame, prep.target_pose, obs.motions)
        rgb = covisible_composite(
          rgb, depth, image, pixels, cond.beyond, cfg.composite_blend, cfg.hidden_gate_tol, cfg.composite_seam
        )
      t0 = time.perf_counter()
      seg = target_labels(cond, prep.source, prep.target_pose, prep.motions)
      t["labels"] = time.perf_counter() - t0
      t["batch"] = b
      outs.append(
        StepResult(
          rgb,
          depth,
          seg,
          prep.target_pose,
          cond,
          prep.prompt,
          rgb_grid,
          depth_grid,
          part,
          t,
        )
      )
    counts = [p.prompt.counts for p in preps]
    log.info(
      "%d step(s) (%d prompts): %s flow / %s sparse-depth / %s rendered-rgb evidence patches, %s depth + %s rgb queried, "
      "%d sample(s); geometry %.2fs, encode %.2fs, sample %.2fs, decode %.2fs",
      b,
      padded,
      [c["flow"] for c in counts],
      [c["depth_sparse"] for c in counts],
      [c["rgb_sparse"] for c in counts],
      [c["depth_query"] for c in counts],
      [c["rgb_query"] for c in counts],
      num_samples,
      sum(p.timings["geometry"] for p in preps),
      preps[0].timings["encode"],
      sample_s,
      decode_s,
    )
    return outs

  def start(self, first: Frame) -> Rollout:
    """A multi-step rollout from an observed first frame (see rollout.py)."""
    return Rollout(self, first)
