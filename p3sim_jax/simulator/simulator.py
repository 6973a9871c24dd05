"""The P3Sim simulator: Gamma's conditioning -> HLQ codes -> a prompt -> Psi samples -> frames.

    sim = Simulator(sampler, vocab, {"rgb": c_rgb, "depth": c_depth, "flow": c_flow}, SimulatorConfig())
    out = sim.step(source_frame, target_pose, motions, key=0)        # one step, Gamma from the frame
    out = sim.step(source_frame, target_pose, motions, key=0, num_samples=8)   # 8 futures
    run = sim.start(first_frame); run.step(pose_1, motions_1); run.step(pose_2, motions_2)  # rollout.py

A step (see prompt.py for the exact token layout):
  1. Gamma: flow F_{src->tgt}, sparse target depth D^sparse and their per-patch validity.
  2. The codecs encode I_src, D_src, F (valid patches), D^sparse (valid patches).
  3. Psi samples the missing target-depth patches, then every target RGB patch.
  4. The codecs decode the drawn codes; target labels come from the moved geometry.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping

import jax
import numpy as np

from geometry import Conditioning, geometrize, validation
from p3sim_jax.sampling import Sampler, SampleResult
from p3sim_jax.sampling.keys import as_key
from p3sim_jax.sequence import Vocabulary
from p3sim_jax.simulator.config import SimulatorConfig
from p3sim_jax.simulator.frame import Frame, check_frame, check_motions
from p3sim_jax.simulator.labels import target_labels
from p3sim_jax.simulator.prompt import SlotLayout, StepPrompt, step_prompt

log = logging.getLogger(__name__)
CODEC_FIELDS = ("modality", "patch", "n_codes", "codebook_size", "encode", "decode")


@dataclasses.dataclass
class StepResult:
  """One step's prediction. Sample-leading arrays have S = num_samples rows."""

  rgb: np.ndarray  # (S, H, W, 3) float32 in [0, 1]
  depth: np.ndarray  # (S, H, W) float32 z-depth (0 = none)
  seg: np.ndarray | None  # (H, W) int32 target labels (None: the source had none)
  target_pose: np.ndarray  # (4, 4)
  conditioning: Conditioning  # Gamma's output for this step
  prompt: StepPrompt  # the prompt, its layout, masks and per-segment patch counts
  rgb_codes: np.ndarray  # (S, G, G, n_rgb) int32 sampled target RGB codes
  depth_codes: np.ndarray  # (S, G, G, n_depth) int32 target depth codes (evidence + sampled)
  samples: SampleResult  # the sampler's raw output (tokens, logprobs, timings)
  timings: dict  # seconds: geometry, encode, sample, decode, labels

  def frame(self, sample: int = 0, K: np.ndarray | None = None) -> Frame:
    """The predicted frame of one sample (the next step's source)."""
    return Frame(self.rgb[sample], self.depth[sample], K, self.target_pose, self.seg)


@dataclasses.dataclass
class PreparedStep:
  """A step up to its prompt (`Simulator.prepare`): what `step` then samples."""

  source: Frame  # the checked source frame
  target_pose: np.ndarray  # (4, 4)
  motions: dict | None
  conditioning: Conditioning  # Gamma's output
  prompt: StepPrompt
  sample_key: jax.Array  # the key `step` samples with
  timings: dict  # seconds: geometry, encode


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
    """Gamma from one frame (geometry.geometrize)."""
    return geometrize(
      source.depth, source.K, source.pose, target_pose, seg=source.seg, motions=motions, config=self.config.geometrizer
    )

  def _encode(self, modality: str, x: np.ndarray) -> np.ndarray:
    return np.asarray(self.codecs[modality].encode(np.asarray(x, np.float32)), np.int32)

  def _decode(self, modality: str, codes: np.ndarray) -> np.ndarray:
    return np.asarray(self.codecs[modality].decode(np.asarray(codes, np.int32)), np.float32)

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
    cfg, vocab = self.config, self.vocab
    if not isinstance(source, Frame):
      raise ValueError(f"source must be a Frame (Simulator.frame builds one), got {type(source).__name__}")
    source = check_frame(source.rgb, source.depth, source.K, source.pose, source.seg, size=self.image_size)
    target_pose = validation.check_se3("target_pose", target_pose)
    motions = check_motions(motions)
    if anchor_rgb is not None:
      anchor_rgb = check_frame(anchor_rgb, source.depth, source.K, source.pose, size=self.image_size, name="anchor").rgb
    layout = SlotLayout.for_step(vocab, anchor_rgb is not None)
    order_key, sample_key = jax.random.split(as_key(key))
    rng = np.random.default_rng(np.asarray(jax.random.key_data(order_key)).astype(np.uint32))
    t = {}

    t0 = time.perf_counter()
    if conditioning is None:
      conditioning = self.condition(source, target_pose, motions)
    cond = conditioning
    if cond.depth.shape != source.size:
      raise ValueError(f"conditioning is {cond.depth.shape}, the source frame {source.size}")
    patch = vocab.patch_size
    depth_valid = cond.patch_valid(patch, "depth")
    flow_valid = cond.patch_valid(patch, "flow")
    t["geometry"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    rgbs = [source.rgb] if anchor_rgb is None else [anchor_rgb, source.rgb]
    rgb_codes = self._encode("rgb", np.stack(rgbs))
    depths = [source.depth] + ([cond.depth] if cfg.use_sparse_depth else [])
    depth_codes = self._encode("depth", np.stack(depths)[..., None])
    flow_codes = self._encode("flow", cond.flow[None])[0] if cfg.use_flow else None
    t["encode"] = time.perf_counter() - t0

    sp = step_prompt(
      vocab,
      rng,
      layout,
      rgb_context=rgb_codes[-1],
      depth_context=depth_codes[0],
      depth_sparse=depth_codes[1] if cfg.use_sparse_depth else None,
      depth_valid=depth_valid,
      flow=flow_codes,
      flow_valid=flow_valid,
      rgb_anchor=rgb_codes[0] if anchor_rgb is not None else None,
      sample_depth=cfg.sample_depth,
    )
    return PreparedStep(source, target_pose, motions, cond, sp, sample_key, t)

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
    cfg, vocab = self.config, self.vocab
    num_samples = int(num_samples)
    if num_samples < 1:
      raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    prep = self.prepare(source, target_pose, motions, key=key, anchor_rgb=anchor_rgb, conditioning=conditioning)
    source, target_pose, motions, cond, sp = prep.source, prep.target_pose, prep.motions, prep.conditioning, prep.prompt
    t, layout, patch = dict(prep.timings), sp.layout, vocab.patch_size
    t0 = time.perf_counter()
    result = self.sampler.sample(sp.prompt, prep.sample_key, cfg.sampling(), num_samples=num_samples)
    t["sample"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    target = layout.target
    rgb_grid = result.code_grid(vocab, "rgb", target)
    depth_grid = result.code_grid(vocab, "depth", target)
    if np.any(rgb_grid < 0):
      raise RuntimeError("the sampler left target RGB patches unanswered")  # every patch is queried
    present = np.all(depth_grid >= 0, axis=-1)  # (S, G, G)
    rgb = self._decode("rgb", rgb_grid)
    depth = self._decode("depth", np.maximum(depth_grid, 0))[..., 0]
    hole = np.repeat(np.repeat(~present, patch, axis=1), patch, axis=2)
    depth = np.where(hole, 0.0, depth).astype(np.float32)  # patches neither given nor sampled
    if cfg.paste_evidence_depth and cfg.use_sparse_depth:
      depth = np.where(cond.depth_valid[None], cond.depth[None], depth).astype(np.float32)
    t["decode"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    seg = target_labels(cond, source, target_pose, motions)
    t["labels"] = time.perf_counter() - t0
    log.info(
      "step: %s evidence patches, %d depth + %d rgb queried, %d sample(s); %s",
      {k: v for k, v in sp.counts.items() if k in ("flow", "depth_sparse")},
      sp.counts["depth_query"],
      sp.counts["rgb_query"],
      num_samples,
      ", ".join(f"{k} {v:.2f}s" for k, v in t.items()),
    )
    return StepResult(
      np.clip(rgb, 0, 1).astype(np.float32), depth, seg, target_pose, cond, sp, rgb_grid, depth_grid, result, t
    )

  def start(self, first: Frame):
    """A multi-step rollout from an observed first frame (see rollout.py)."""
    from p3sim_jax.simulator.rollout import Rollout

    return Rollout(self, first)
