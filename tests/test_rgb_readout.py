"""The target-RGB readout (SimulatorConfig.rgb_readout; p3sim_jax/simulator/readout.py).

On the shared tiny untrained Psi with a random HLQ RGB codec (code book 64): the codec
decodes a code's code-book latent exactly as it decodes the code; "mean" draws the same codes
as "sample" and replaces each drawn code position's latent by the expectation under the
sampler's logits (evidence positions keep their own code's); when every drawn value's
distribution is one-hot, "mean" decodes what "sample" decodes; partial dynamics reads out
the same way; bad latents and a codec without a code book are clear errors.
"""

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from data_pipeline.reference_codec import ReferenceCodec
from p3sim_jax.sampling.plan import SAMPLE
from p3sim_jax.simulator import Simulator, SimulatorConfig
from p3sim_jax.simulator.partial import PartialDynamics
from p3sim_jax.simulator.readout import drawn_cells, mean_latents
from p3sim_jax.tokenizer import HLQ, Codec, CodecError, HLQConfig
from tests.fixtures import tiny_sim
from tests.fixtures.simulator import SMALL_HLQ


@pytest.fixture(scope="module")
def rgb_codec():
  vocab = tiny_sim.tiny_simulator().vocab
  cfg = HLQConfig(modality="rgb", n_codes=vocab.specs["rgb"].n_codes, **{**SMALL_HLQ, "levels": (4, 4, 4)})
  assert int(np.prod(cfg.levels)) == vocab.specs["rgb"].codebook_size
  return Codec(cfg, jax.jit(lambda: nnx.state(HLQ(cfg, rngs=nnx.Rngs(3))))())


def _sim(rgb_codec, **fields) -> Simulator:
  base = tiny_sim.tiny_simulator()  # one compiled sampler for every variant
  cfg = SimulatorConfig(**{**base.config.__dict__, **fields})
  return Simulator(base.sampler, base.vocab, {**base.codecs, "rgb": rgb_codec}, cfg)


@pytest.fixture(scope="module")
def clip():
  return tiny_sim.joint_clip()


@pytest.fixture(scope="module")
def steps(rgb_codec, clip):
  first = tiny_sim.first_frame(clip)
  args = (first, clip.poses[1], clip.motions(0, 1))
  return {
    readout: _sim(rgb_codec, rgb_evidence="geometry", rgb_readout=readout).step(*args, key=4, num_samples=2)
    for readout in ("sample", "mean")
  }


def test_codec_decodes_a_codes_latent_as_the_code(rgb_codec):
  codes = np.random.default_rng(0).integers(0, rgb_codec.codebook_size, (3, 4, 4, rgb_codec.n_codes))
  book = rgb_codec.codebook
  assert book.shape == (rgb_codec.codebook_size, 3) and np.abs(book).max() == 1.0
  np.testing.assert_allclose(rgb_codec.decode_latents(book[codes]), rgb_codec.decode(codes), atol=1e-6)
  # A point between two entries decodes to something else than either.
  mid = 0.5 * (book[codes] + book[(codes + 1) % rgb_codec.codebook_size])
  assert not np.allclose(rgb_codec.decode_latents(mid), rgb_codec.decode(codes), atol=1e-3)


@pytest.mark.parametrize(
  "latents, match",
  [
    (np.zeros((1, 4, 4, 4), np.float32), "expected"),
    (np.zeros((1, 4, 4, 4, 3), np.int32), "floats"),
    (np.full((1, 4, 4, 4, 3), 1.5, np.float32), r"\[-1, 1\]"),
    (np.full((1, 4, 4, 4, 3), np.nan, np.float32), "finite"),
    (np.zeros((0, 4, 4, 4, 3), np.float32), "empty"),
  ],
)
def test_bad_latents_are_clear_errors(rgb_codec, latents, match):
  with pytest.raises(CodecError, match=match):
    rgb_codec.decode_latents(latents)


def test_mean_draws_the_same_codes_and_decodes_their_expected_latents(steps, rgb_codec):
  sample, mean = steps["sample"], steps["mean"]
  # The readout changes nothing the sampler draws.
  np.testing.assert_array_equal(sample.rgb_codes, mean.rgb_codes)
  np.testing.assert_array_equal(sample.depth, mean.depth)
  vocab, prompt, result = tiny_sim.tiny_simulator().vocab, mean.prompt.prompt, mean.samples
  slot = mean.prompt.layout.target
  book = rgb_codec.codebook
  lat = mean_latents(vocab, prompt, result, result.code_grid(vocab, "rgb", slot), book, "rgb", slot)
  assert lat.shape == (2, 4, 4, rgb_codec.n_codes, 3)
  # Evidence positions keep their code's latent; drawn ones hold sum_k p_k codebook[k], with
  # p the softmax of the sampler's logits over the value's id range (computed here by id).
  draws, y, x, c = drawn_cells(vocab, prompt, "rgb", slot)
  ev = mean.prompt.rgb_evidence
  assert draws.size == (~ev).sum() * rgb_codec.n_codes and not ev[y, x].any()
  np.testing.assert_array_equal(lat[:, ev], book[mean.rgb_codes[:, ev]])
  lo = prompt.query.value_lo[prompt.query.tokens == SAMPLE][draws]
  for r in range(2):
    for j, yy, xx, cc, l in list(zip(draws, y, x, c, lo))[:5]:
      ids = result.logit_starts[r, j] + np.arange(result.logits.shape[-1])
      logit = np.where((ids >= l) & (ids < l + len(book)), result.logits[r, j], -np.inf)
      p = np.asarray(jax.nn.softmax(logit))[np.searchsorted(ids, l) + np.arange(len(book))]
      np.testing.assert_allclose(lat[r, yy, xx, cc], p @ book, atol=1e-5)
  np.testing.assert_allclose(mean.rgb, np.clip(rgb_codec.decode_latents(lat), 0, 1), atol=1e-6)
  # An untrained Psi is unsure: its expected latents are not its draws.
  assert np.abs(mean.rgb - sample.rgb)[:, ~np.repeat(np.repeat(ev, 16, 0), 16, 1)].mean() > 1e-3


def test_mean_of_one_hot_distributions_is_the_sample_readout(steps, rgb_codec):
  sample, mean = steps["sample"], steps["mean"]
  result = mean.samples
  starts = result.logit_starts[..., None] + np.arange(result.logits.shape[-1])
  one_hot = np.where(starts == result.values[..., None], 0.0, -np.inf).astype(np.float32)
  sharp = dataclasses.replace(result, logits=one_hot)
  sim = _sim(rgb_codec, rgb_evidence="geometry", rgb_readout="mean")
  slot = mean.prompt.layout.target
  [rgb] = sim.decode_rgb([sharp.code_grid(sim.vocab, "rgb", slot)], [sharp], [mean.prompt.prompt], [slot])
  np.testing.assert_allclose(rgb, sample.rgb, atol=1e-6)


def test_partial_dynamics_reads_out_the_same_way(rgb_codec, clip):
  first = tiny_sim.first_frame(clip)
  known = {k: v for k, v in list(clip.motions(0, 1).items())[:1]}
  outs = {
    r: PartialDynamics(_sim(rgb_codec, rgb_readout=r)).step(first, clip.poses[1], known, key=2)
    for r in ("sample", "mean")
  }
  np.testing.assert_array_equal(outs["sample"].samples.values, outs["mean"].samples.values)
  assert outs["mean"].samples.logits is not None and outs["sample"].samples.logits is None
  assert not np.allclose(outs["sample"].rgb, outs["mean"].rgb, atol=1e-3)


def test_partial_dynamics_reads_its_flow_out_the_same_way(clip):
  vocab = tiny_sim.tiny_simulator().vocab
  cfg = HLQConfig(modality="flow", n_codes=vocab.specs["flow"].n_codes, **{**SMALL_HLQ, "levels": (4, 4, 4)})
  flow_codec = Codec(cfg, jax.jit(lambda: nnx.state(HLQ(cfg, rngs=nnx.Rngs(5))))())
  base = tiny_sim.tiny_simulator()
  first = tiny_sim.first_frame(clip)
  known = {k: v for k, v in list(clip.motions(0, 1).items())[:1]}
  outs = {}
  for r in ("sample", "mean"):
    sim = Simulator(
      base.sampler,
      base.vocab,
      {**base.codecs, "flow": flow_codec},
      SimulatorConfig(**{**base.config.__dict__, "flow_readout": r}),
    )
    outs[r] = PartialDynamics(sim).step(first, clip.poses[1], known, key=2)
  sample, mean = outs["sample"], outs["mean"]
  np.testing.assert_array_equal(sample.samples.values, mean.samples.values)
  known_px = mean.flow_known
  np.testing.assert_array_equal(sample.flow[:, known_px], mean.flow[:, known_px])  # given flow is exact either way
  assert not np.allclose(sample.flow[:, ~known_px], mean.flow[:, ~known_px], atol=1e-3)
  np.testing.assert_array_equal(sample.rgb, mean.rgb)  # RGB is read out as before


def test_mean_needs_a_codec_with_a_code_book():
  base = tiny_sim.tiny_simulator()
  assert isinstance(base.codecs["rgb"], ReferenceCodec)
  with pytest.raises(ValueError, match="code book"):
    Simulator(base.sampler, base.vocab, base.codecs, SimulatorConfig(rgb_readout="mean"))
  with pytest.raises(ValueError, match="flow codec with a latent code book"):
    Simulator(base.sampler, base.vocab, base.codecs, SimulatorConfig(flow_readout="mean"))
  with pytest.raises(ValueError, match="rgb_readout"):
    SimulatorConfig(rgb_readout="median")
  with pytest.raises(ValueError, match="flow_readout"):
    SimulatorConfig(flow_readout="median")
