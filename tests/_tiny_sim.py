"""One tiny random-weight simulator (64 px, reference codecs) shared by the partial-dynamics,
amodal and experiments.simulate tests, so the sampler compiles once per test session, and
the simulator tests' joint-case clip (not a test module)."""

from __future__ import annotations

import dataclasses
import functools

from ml_collections import ConfigDict

SIZE = 64


def simulate_config(task: str = "nvs", out: str = "") -> ConfigDict:
  """experiments/configs/simulate.py at 64 px with 64-code reference codecs, one step, one sample."""
  from experiments.configs import simulate as simulate_config_file

  c = simulate_config_file.get_config()
  c.pretrain.sequence.image_size = SIZE
  for m in ("rgb", "depth", "flow"):
    c.pretrain.sequence.modalities[m].codebook_size = 64  # reference codecs: 4 levels per RGB channel
  c.simulator.memory.resolution = 24
  c.task, c.steps, c.samples, c.frames, c.out = task, 1, 1, 2, out
  return c


def micro_psi(vocab, seed: int = 0, **overrides):
  """The simulator tests' Psi: one layer of width 32 (fp32, plain attention), random weights;
  `overrides` replace PsiConfig fields (e.g. unrolled layers, which keep one cache per layer)."""
  from p3sim_jax.model import PsiConfig, init_psi

  cfg = PsiConfig(
    vocab_size=vocab.vocab_size,
    num_token_types=vocab.num_token_types,
    d_model=32,
    num_layers=1,
    num_heads=2,
    head_dim=16,
    mlp_dim=64,
    attention="xla",
    remat="none",
    compute_dtype="float32",
  )
  return init_psi(dataclasses.replace(cfg, **overrides), seed=seed)


@functools.cache
def tiny_simulator():
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator import Simulator, SimulatorConfig

  c = simulate_config()
  vocab = Vocabulary.from_config(c.pretrain.sequence)
  psi = micro_psi(vocab)
  codecs = {m: ReferenceCodec(m, s.n_codes, s.codebook_size, 16) for m, s in vocab.specs.items()}
  # Buckets that hold every prompt of these tests (at most ~400 tokens, ~200 values): one shape.
  return Simulator.from_model(
    psi, vocab, codecs, SimulatorConfig.from_config(c.simulator), length_bucket=512, step_bucket=256
  )


@functools.cache
def joint_clip():
  """A 3-frame joint-case clip at SIZE (seed 7): the camera and the objects move."""
  from data_pipeline.synthetic import SyntheticConfig, generate_clip
  from data_pipeline.synthetic.heldout import CASE_OVERRIDES

  return generate_clip(7, SyntheticConfig(size=SIZE, frames=3, **CASE_OVERRIDES["joint"]))


def first_frame(clip):
  """The clip's frame 0 as the simulator's checked source Frame."""
  from p3sim_jax.simulator import check_frame

  return check_frame(clip.rgb[0], clip.depth[0], clip.K, clip.poses[0], clip.seg[0])
