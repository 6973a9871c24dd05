"""The simulator on a tiny untrained Psi and randomly initialised HLQ codecs at 64 px
(flow: the reference codec).

Checks: the prompt holds exactly the evidence Gamma marks valid (patch counts and the
parsed evidence itself, codes equal to the codec's), every query pointer is answered by a
value in its code position's range, same key -> same prediction, different samples
differ, the rollout memory grows and switches to the anchored 3-slot layout, target
labels follow Gamma's first hits, the evaluation predictor (with resampling), checkpoint
loading, and clear ValueErrors for bad inputs.
"""

import jax
import numpy as np
import pytest
from flax import nnx

from geometry import MemoryConfig
from geometry.conditioning import HIT_SURFACE
from p3sim_jax.eval.items import PredictorInput
from p3sim_jax.sequence import parse
from p3sim_jax.simulator import Simulator, SimulatorConfig
from p3sim_jax.simulator.predictor import SimulatorPredictor
from tests.fixtures import tiny_sim
from tests.fixtures.simulator import CODEBOOK, SIZE, VOCAB, random_codec
from tests.fixtures.tiny_sim import micro_psi

P = VOCAB.num_patches


@pytest.fixture(scope="module")
def codecs():
  # HLQ (random weights) for rgb and depth; flow through the training-free reference codec,
  # which also checks that any object with the codec protocol works.
  from data_pipeline.reference_codec import ReferenceCodec

  return {
    "rgb": random_codec("rgb", 4, 1),
    "depth": random_codec("depth", 2, 2),
    "flow": ReferenceCodec("flow", 2, CODEBOOK, 16),
  }


@pytest.fixture(scope="module")
def sim(codecs):
  psi = micro_psi(VOCAB)
  cfg = SimulatorConfig(memory=MemoryConfig(resolution=32))
  # Buckets large enough that every prompt here (at most 384 tokens, 96 values) compiles to one shape.
  return Simulator.from_model(psi, VOCAB, codecs, cfg, length_bucket=512, step_bucket=128, prefill_chunk=512)


@pytest.fixture(scope="module")
def clip():
  return tiny_sim.joint_clip()


@pytest.fixture(scope="module")
def first(clip):
  return tiny_sim.first_frame(clip)


@pytest.fixture(scope="module")
def step1(sim, clip, first):
  return sim.step(first, clip.poses[1], clip.motions(0, 1), key=3, num_samples=2)


def test_prompt_holds_exactly_the_evidence_gamma_marks_valid(step1, codecs):
  cond, sp = step1.conditioning, step1.prompt
  depth_valid, flow_valid = cond.patch_valid(16, "depth"), cond.patch_valid(16, "flow")
  assert 0 < depth_valid.sum() < P and flow_valid.sum() > 0  # a partial-evidence case
  c = sp.counts
  assert (c["rgb_context"], c["depth_context"], c["rgb_anchor"]) == (P, P, 0)
  assert c["flow"] == flow_valid.sum() and c["depth_sparse"] == depth_valid.sum()
  assert c["depth_query"] == P - depth_valid.sum() and c["rgb_query"] == P
  ev = parse(VOCAB, sp.prompt.evidence.tokens)
  np.testing.assert_array_equal(ev.present[("depth", 1)], depth_valid)
  np.testing.assert_array_equal(ev.present[("flow", 1)], flow_valid)
  assert ev.present[("rgb", 0)].all() and ev.present[("depth", 0)].all() and ("rgb", 1) not in ev.present
  want = np.asarray(codecs["depth"].encode(cond.depth[None, ..., None]))[0]
  np.testing.assert_array_equal(ev.codes[("depth", 1)][depth_valid], want[depth_valid])
  want = np.asarray(codecs["flow"].encode(cond.flow[None]))[0]
  np.testing.assert_array_equal(ev.codes[("flow", 1)][flow_valid], want[flow_valid])
  # Queries: the missing depth patches first, then every RGB patch; the evidence depth is never re-queried.
  q = sp.prompt.query
  ptr = q.tokens[q.tokens >= 0]
  n_depth = int(c["depth_query"])
  assert np.all(VOCAB.np_modality_of_id[ptr[:n_depth]] == VOCAB.modality_index["depth"])
  assert np.all(VOCAB.np_modality_of_id[ptr[n_depth:]] == VOCAB.modality_index["rgb"])
  queried = ptr[:n_depth] - VOCAB.pointer_id("depth", 1, 0)
  assert not depth_valid.ravel()[queried].any()


def test_every_query_is_answered_in_its_range(step1):
  s, q = step1.samples, step1.prompt.prompt.query
  drawn = q.tokens == -1
  assert np.all(s.num_values == drawn.sum()) and drawn.sum() == 4 * P + 2 * step1.prompt.counts["depth_query"]
  lo, hi = q.value_lo[drawn], q.value_hi[drawn]
  assert np.all((s.values >= lo) & (s.values < hi))
  assert step1.rgb_codes.shape == (2, 4, 4, 4) and np.all((step1.rgb_codes >= 0) & (step1.rgb_codes < CODEBOOK))
  assert np.all((step1.depth_codes >= 0) & (step1.depth_codes < CODEBOOK))  # evidence + sampled = every patch
  assert step1.rgb.shape == (2, SIZE, SIZE, 3) and step1.rgb.min() >= 0 and step1.rgb.max() <= 1
  assert step1.depth.shape == (2, SIZE, SIZE) and np.all(np.isfinite(step1.depth))
  # Gamma's exact depth is kept where it is valid.
  cond = step1.conditioning
  np.testing.assert_array_equal(
    step1.depth[:, cond.depth_valid], np.broadcast_to(cond.depth[cond.depth_valid], (2, cond.depth_valid.sum()))
  )


def test_samples_differ_and_keys_reproduce(sim, clip, first, step1):
  assert not np.array_equal(step1.rgb_codes[0], step1.rgb_codes[1])
  again = sim.step(first, clip.poses[1], clip.motions(0, 1), key=3, num_samples=2)
  np.testing.assert_array_equal(again.rgb_codes, step1.rgb_codes)
  np.testing.assert_array_equal(again.prompt.prompt.evidence.tokens, step1.prompt.prompt.evidence.tokens)
  np.testing.assert_array_equal(again.rgb, step1.rgb)
  other = sim.step(first, clip.poses[1], clip.motions(0, 1), key=4, num_samples=1)
  assert not np.array_equal(other.prompt.prompt.evidence.tokens, step1.prompt.prompt.evidence.tokens)


def test_target_labels_follow_gammas_first_hits(step1, clip):
  cond, seg = step1.conditioning, step1.seg
  assert seg.dtype == np.int32 and seg.shape == (SIZE, SIZE)
  hit = cond.hit_kind == HIT_SURFACE
  np.testing.assert_array_equal(seg[hit], cond.hit_label[hit])
  assert np.mean(seg == clip.seg[1]) > 0.8  # labels of the true target frame, mostly


def test_rollout_memory_grows_and_anchors_the_first_frame(sim, clip, first):
  run = sim.start(first)
  assert run.memory.frames == 1
  a = run.step(clip.poses[1], clip.motions(0, 1), key=0)
  assert run.memory.frames == 2 and a.prompt.layout.target == 1 and a.prompt.counts["rgb_anchor"] == 0
  b = run.step(clip.poses[2], clip.motions(1, 2), key=1)
  assert run.memory.frames == 3 and len(run.frames) == 3
  assert (b.prompt.layout.anchor, b.prompt.layout.context, b.prompt.layout.target) == (0, 1, 2)
  assert b.prompt.counts["rgb_anchor"] == P
  ev = parse(VOCAB, b.prompt.prompt.evidence.tokens)
  assert set(ev.present) >= {("rgb", 0), ("rgb", 1), ("depth", 1)} and ("depth", 0) not in ev.present
  # The anchor is the observed first frame's code grid, the context the latest prediction's.
  np.testing.assert_array_equal(ev.codes[("rgb", 0)], np.asarray(sim.codecs["rgb"].encode(first.rgb[None]))[0])
  np.testing.assert_array_equal(ev.codes[("rgb", 1)], np.asarray(sim.codecs["rgb"].encode(a.rgb[:1]))[0])


def test_predictor_resamples_and_answers(sim, clip):
  big = 2 * SIZE
  rgb = np.repeat(np.repeat(clip.rgb[0], 2, 0), 2, 1)
  depth = np.repeat(np.repeat(clip.depth[0], 2, 0), 2, 1)
  seg = np.repeat(np.repeat(clip.seg[0], 2, 0), 2, 1).astype(np.int32)
  K = clip.K.copy()
  K[:2] *= 2
  K[:2, 2] += 0.5
  inp = PredictorInput("case/a", rgb[None], clip.poses[:1], K, clip.poses[1], depth[None], seg, clip.motions(0, 1))
  pred = SimulatorPredictor(sim).predict(inp)
  assert pred.rgb.shape == (big, big, 3) and pred.depth.shape == (big, big) and pred.seg.shape == (big, big)
  assert pred.rgb.min() >= 0 and pred.rgb.max() <= 1 and pred.seg.dtype == np.int32
  again = SimulatorPredictor(sim).predict(inp)
  np.testing.assert_array_equal(again.rgb, pred.rgb)  # the key comes from the item's name


def test_bad_inputs_give_clear_errors(sim, clip, first, codecs):
  bad = clip.motions(0, 1)
  label = next(iter(bad))
  bad[label] = bad[label] @ np.diag([1.0, 1.0, -1.0, 1.0])
  with pytest.raises(ValueError, match="SE\\(3\\)"):
    sim.step(first, clip.poses[1], bad)
  with pytest.raises(ValueError, match="target_pose"):
    sim.step(first, clip.poses[1] * 2.0, None)
  with pytest.raises(ValueError, match="64x64"):
    sim.frame(clip.rgb[0][:32, :32], clip.depth[0][:32, :32], clip.K, clip.poses[0])
  with pytest.raises(ValueError, match="depth must be"):
    sim.frame(clip.rgb[0], clip.depth[0][:32], clip.K, clip.poses[0])
  # docs/validity.md: NaN depth is "no measurement" (stored as 0), negative depth an error
  assert not sim.frame(clip.rgb[0], np.full((SIZE, SIZE), np.nan, np.float32), clip.K, clip.poses[0]).depth.any()
  with pytest.raises(ValueError, match="negative"):
    sim.frame(clip.rgb[0], -clip.depth[0], clip.K, clip.poses[0])
  with pytest.raises(ValueError, match=r"\[0, 1\]"):
    sim.frame(clip.rgb[0] * 255, clip.depth[0], clip.K, clip.poses[0])
  with pytest.raises(ValueError, match="Frame"):
    sim.step(clip.rgb[0], clip.poses[1])
  with pytest.raises(ValueError, match="does not fit the vocabulary"):
    Simulator(sim.sampler, VOCAB, {**codecs, "rgb": codecs["depth"]})
  with pytest.raises(ValueError, match="flow codec"):
    Simulator(sim.sampler, VOCAB, {"rgb": codecs["rgb"], "depth": codecs["depth"]})


def test_load_psi_restores_only_the_parameters_of_a_pretraining_checkpoint(tmp_path, monkeypatch):
  from p3sim_jax import parallel
  from p3sim_jax.simulator.build import load_psi
  from p3sim_jax.train import optimizer as optimizer_lib
  from p3sim_jax.train.checkpoint import Checkpointer
  from p3sim_jax.train.state import build
  from tests.fixtures.psi import micro_config

  config = micro_config()
  mesh = parallel.make_mesh(config.mesh, devices=jax.devices()[:1])  # one device: cheap to compile
  state = build(config, mesh).init_state(5)

  class Source:
    def get_state(self):
      return {"next_step": 0}

  ckpt = Checkpointer(str(tmp_path / "checkpoints"), keep=0, every=1, async_save=False)
  ckpt.save(3, state, Source(), force=True)
  # step 4: the same parameters beside an optimizer state no optimizer of the config has
  # (a restore that read the Adam moments into the config's layout would fail on it)
  ckpt.save(4, {**state, "opt_state": {"not_adam": np.zeros(7, np.float32)}}, Source(), force=True)
  ckpt.close()

  def no_optimizer(*args, **kwargs):
    raise AssertionError("load_psi built an optimizer")

  monkeypatch.setattr(optimizer_lib, "make_optimizer", no_optimizer)
  for want in (3, 4):
    model, step = load_psi(config, str(tmp_path), want)
    assert step == want
    got = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), got, state["params"])
  assert load_psi(config, str(tmp_path))[1] == 4  # the latest
  with pytest.raises(FileNotFoundError, match="no checkpoints"):
    load_psi(config, str(tmp_path / "nowhere"))


def test_teacher_forced_answer_matches_the_sampled_sequence(sim, step1):
  from p3sim_jax.simulator.teacher_forcing import answer_nll, fill_answers

  codes = {"rgb": step1.rgb_codes[0], "depth": step1.depth_codes[0]}
  filled = fill_answers(VOCAB, step1.prompt, codes)
  s = step1.samples
  full = s.tokens[0, : s.lengths[0]]
  np.testing.assert_array_equal(np.concatenate([step1.prompt.prompt.evidence.tokens, filled]), full)
  model = nnx.merge(sim.sampler.graphdef, sim.sampler.params)
  nll = answer_nll(model, VOCAB, step1.prompt, codes, normalize="vocab")
  # The sampler's log-probabilities of the values it drew (cached decoding) give the same mean NLL.
  np.testing.assert_allclose(nll["all"], -s.logprobs[0, : s.num_values[0]].mean(), rtol=1e-3)
  in_range = answer_nll(model, VOCAB, step1.prompt, codes)
  assert in_range["all"] < nll["all"] and set(in_range) == {"all", "rgb", "depth"}


def test_config_blocks_parse_and_unknown_keys_fail():
  from experiments.configs import rollout as rollout_config

  c = rollout_config.get_config()
  parsed = SimulatorConfig.from_config(c.simulator)
  assert parsed == SimulatorConfig()  # the config file's block is the defaults
  with c.simulator.unlocked():
    c.simulator.memory.bounds.hi = (1.0, 1.0, 1.0)
  assert SimulatorConfig.from_config(c.simulator).memory.bounds == ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
  with pytest.raises(ValueError, match="unknown simulator config keys"):
    SimulatorConfig.from_config({"temprature": 1.0})
  with pytest.raises(ValueError, match="conditioning"):
    SimulatorConfig(conditioning="oracle")


def test_sampling_presets():
  from p3sim_jax.simulator import SimulatorConfig
  from p3sim_jax.simulator.config import sampling_preset

  paper = SimulatorConfig()
  assert sampling_preset("paper") == dict(
    temperature=paper.temperature, top_k=paper.top_k, top_p=paper.top_p, greedy=False
  )
  assert sampling_preset("greedy")["greedy"] is True
  assert sampling_preset("t0.5") == dict(temperature=0.5, top_k=1000, top_p=0.9, greedy=False)
  for bad in ("t0", "t-1", "tx", "hot"):
    with pytest.raises(ValueError, match="sampling preset"):
      sampling_preset(bad)
