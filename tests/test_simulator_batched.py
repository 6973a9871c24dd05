"""Batched simulator steps (Simulator.step_many) on the 8-device CPU mesh.

The tiny untrained Psi and random HLQ codecs of test_simulator.py, with the sampler under a
(data 2, fsdp 4) mesh. Checks: B items in one sampler call give exactly what B separate
`step` calls give with the same keys (mixed layouts: some items anchored, others not;
different evidence counts; with several samples and a batch padded to the shards), the
per-prompt keys of the sampler, and that after a warm-up no batch of mixed evidence counts
(nor a shorter batch padded to the full one) compiles anything: codecs nor sampler.
"""

import jax
import numpy as np
import pytest
from ml_collections import ConfigDict

from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.heldout import CASE_OVERRIDES
from geometry import MemoryConfig
from p3sim_jax import parallel
from p3sim_jax.sampling.sampler import rules_for_rows
from p3sim_jax.simulator import Simulator, SimulatorConfig, StepItem, check_frame
from p3sim_jax.simulator.compiles import CompileCounter
from tests.fixtures.simulator import VOCAB, random_codec
from tests.fixtures.tiny_sim import micro_psi

SIZE = VOCAB.image_size


def make_simulator(**psi_overrides):
  from data_pipeline.reference_codec import ReferenceCodec

  codecs = {
    "rgb": random_codec("rgb", 4, 1),
    "depth": random_codec("depth", 2, 2),
    "flow": ReferenceCodec("flow", 2, VOCAB.specs["flow"].codebook_size, 16),
  }
  psi = micro_psi(VOCAB, **psi_overrides)
  mesh = parallel.make_mesh(ConfigDict(dict(data=2, fsdp=-1, tensor=1)))
  cfg = SimulatorConfig(memory=MemoryConfig(resolution=32), conditioning="frame")
  return Simulator.from_model(psi, VOCAB, codecs, cfg, mesh=mesh, length_bucket=512, step_bucket=128, prefill_chunk=512)


@pytest.fixture(scope="module")
def sim():
  return make_simulator()


@pytest.fixture(scope="module")
def clips():
  return [
    generate_clip(s, SyntheticConfig(size=SIZE, frames=4, **CASE_OVERRIDES[c])) for s, c in ((7, "joint"), (8, "nvs"))
  ]


def items_of(clips, pairs, key0: int):
  """StepItems frame a -> b of clip c (anchored on frame 0 when a > 0), keys key0, key0 + 1, ..."""
  out = []
  for k, (c, a, b) in enumerate(pairs):
    clip = clips[c]
    src = check_frame(clip.rgb[a], clip.depth[a], clip.K, clip.poses[a], clip.seg[a])
    motions = None if clip.object_poses is None else clip.motions(a, b)
    anchor = clip.rgb[0] if a > 0 else None
    out.append(StepItem(src, clip.poses[b], motions, key=key0 + k, anchor_rgb=anchor))
  return out


PAIRS = [(0, 0, 1), (0, 0, 3), (1, 0, 2), (0, 1, 2), (1, 2, 3), (0, 2, 3), (1, 0, 1), (1, 1, 3)]


def assert_same_step(got, want):
  np.testing.assert_array_equal(got.samples.tokens, want.samples.tokens)
  np.testing.assert_array_equal(got.samples.values, want.samples.values)
  # log-probabilities to float rounding: the batch's rows are split over the mesh, a single row
  # is replicated, so XLA partitions the same math differently (the draws are bit-identical)
  np.testing.assert_allclose(got.samples.logprobs, want.samples.logprobs, rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(got.rgb_codes, want.rgb_codes)
  np.testing.assert_array_equal(got.depth_codes, want.depth_codes)
  # the codecs' float outputs to rounding likewise: XLA:CPU's convolutions of a batch of 8
  # frames and of 1 round differently in the last bit (the codes are identical)
  np.testing.assert_allclose(got.rgb, want.rgb, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(got.depth, want.depth, rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(got.depth == 0, want.depth == 0)
  np.testing.assert_array_equal(got.seg, want.seg)
  np.testing.assert_array_equal(got.prompt.prompt.evidence.tokens, want.prompt.prompt.evidence.tokens)
  assert got.prompt.layout == want.prompt.layout


def one_by_one(sim, items, num_samples=1):
  return [
    sim.step(it.source, it.target_pose, it.motions, key=it.key, num_samples=num_samples, anchor_rgb=it.anchor_rgb)
    for it in items
  ]


@pytest.fixture(scope="module")
def batch8(sim, clips):
  items = items_of(clips, PAIRS, 10)
  return items, sim.step_many(items)


def test_batch_equals_separate_steps(sim, batch8):
  items, outs = batch8
  assert dict(rules_for_rows(sim.sampler.mesh, sim.sampler.rules, 8))["batch"] == (
    "data",
    "fsdp",
  )  # the 8 rows split over the mesh
  singles = one_by_one(sim, items)
  for got, want in zip(outs, singles):
    assert_same_step(got, want)
  # the batch is not degenerate: mixed layouts and evidence counts, distinct draws
  assert {o.prompt.layout.target for o in outs} == {1, 2}
  assert len({(o.prompt.counts["flow"], o.prompt.counts["depth_sparse"]) for o in outs}) >= 2
  assert len({o.rgb_codes.tobytes() for o in outs}) == len(outs)
  assert all(o.timings["batch"] == 8 for o in outs) and all(s.timings["batch"] == 1 for s in singles)


def test_batch_equals_separate_steps_with_unrolled_layers(clips):
  # unrolled layers keep one KV buffer per layer, written in place before each layer attends
  # (the small config's decode path); scanned layers write after the scan (the fixture's)
  sim = make_simulator(num_layers=2, scan_layers=False)
  items = items_of(clips, PAIRS, 10)
  for got, want in zip(sim.step_many(items), one_by_one(sim, items)):
    assert_same_step(got, want)


def test_padded_batch_with_samples_equals_separate_steps(sim, clips):
  # 3 items x 2 samples = 6 rows: padded to 4 prompts (8 rows over the 8 batch shards)
  items = items_of(clips, PAIRS[2:5], 40)
  assert sim.batch_prompts(3, 2) == 4 and sim.batch_prompts(1, 1) == 1
  outs = sim.step_many(items, num_samples=2)
  for got, want in zip(outs, one_by_one(sim, items, num_samples=2), strict=True):
    assert got.rgb.shape[0] == 2
    assert_same_step(got, want)


def test_sampler_per_prompt_keys_are_one_prompt_calls(sim, batch8):
  from p3sim_jax.sampling.sampler import _row_keys

  keys = [jax.random.key(3), jax.random.key(5)]
  rows = jax.random.key_data(_row_keys(keys, 2, 3))
  for p, k in enumerate(keys):
    np.testing.assert_array_equal(rows[3 * p : 3 * p + 3], jax.random.key_data(_row_keys(k, 1, 3)))
  with pytest.raises(ValueError, match="3 keys for 2 prompts"):
    _row_keys(keys + keys[:1], 2, 1)


def test_no_recompilation_after_warm_up_across_evidence_counts(sim, clips, batch8):
  # warm-up: batch8 (mixed layouts) and one batch without anchors (the rgb codec's other bucket)
  sim.step_many(items_of(clips, [(0, 0, 1), (1, 0, 2), (0, 0, 2), (1, 0, 3)] * 2, 60))
  others = [(1, 0, 3), (0, 1, 3), (0, 0, 2), (1, 2, 1), (0, 3, 1), (1, 1, 0), (0, 2, 0), (1, 3, 2)]
  with CompileCounter() as compiles:
    a = sim.step_many(items_of(clips, others, 70))
    b = sim.step_many(items_of(clips, others[:5], 80), pad_to=8)  # a shorter last batch
    c = sim.step_many(items_of(clips, [(0, 0, 3), (1, 0, 1), (0, 0, 1)], 90), pad_to=8)
  counts = {(o.prompt.counts["flow"], o.prompt.counts["depth_sparse"]) for o in a + b + c}
  assert len(counts) >= 2  # the evidence counts do vary
  assert (len(a), len(b), len(c)) == (8, 5, 3)
  assert compiles.count == 0, f"{compiles.count} compilations after warm-up ({compiles.seconds:.1f}s)"


def test_compile_counter_counts(sim):
  with CompileCounter() as compiles:
    jax.jit(lambda x: x * 3 + 1)(np.arange(7.0))
  assert compiles.count == 1


def test_bad_batches_give_clear_errors(sim, clips):
  items = items_of(clips, PAIRS[:3], 0)
  with pytest.raises(ValueError, match="no items"):
    sim.step_many([])
  with pytest.raises(ValueError, match="pad_to 2 is smaller than the batch"):
    sim.step_many(items, pad_to=2)
  bad = StepItem(items[1].source, np.eye(3), key=1)
  with pytest.raises(ValueError, match="item 1 of the batch: target_pose"):
    sim.step_many([items[0], bad, items[2]])
  with pytest.raises(TypeError, match="item 2 of the batch: key must be"):
    sim.step_many([items[0], items[1], StepItem(items[2].source, items[2].target_pose, key="k")])
  with pytest.raises(ValueError, match="must be a StepItem"):
    sim.step_many([items[0], (items[1].source, items[1].target_pose)])
