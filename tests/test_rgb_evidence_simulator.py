"""The simulator with target-RGB evidence from Gamma and the covisible composite (issue #23).

On the shared tiny untrained Psi (64 px, reference codecs; tests/fixtures/tiny_sim.py): the prompt's
rgb_sparse segment holds the RGB codec's codes of Gamma's render exactly on the patches Gamma
renders reliably and the RGB queries are the others (disjoint, covering); rgb_evidence="none"
gives the paper's prompt bit for bit; the composite takes Gamma's pixels where it sees and
Psi's elsewhere; rollouts and partial dynamics use the same evidence.
"""

import numpy as np
import pytest

from geometry import rgb_evidence
from p3sim_jax.sequence import parse
from p3sim_jax.simulator import Simulator, SimulatorConfig
from p3sim_jax.simulator.composite import composite, composite_weight
from p3sim_jax.simulator.partial import PartialDynamics
from p3sim_jax.simulator.prompt import SlotLayout, step_prompt
from tests.fixtures import tiny_sim

SIZE = tiny_sim.SIZE


def _sim(**fields) -> Simulator:
  base = tiny_sim.tiny_simulator()  # one compiled sampler for every variant
  cfg = SimulatorConfig(**{**base.config.__dict__, **fields})
  return Simulator(base.sampler, base.vocab, base.codecs, cfg)


@pytest.fixture(scope="module")
def clip():
  return tiny_sim.joint_clip()


@pytest.fixture(scope="module")
def first(clip):
  return tiny_sim.first_frame(clip)


@pytest.fixture(scope="module")
def steps(clip, first):
  args = (first, clip.poses[1], clip.motions(0, 1))
  return {
    name: _sim(**fields).step(*args, key=5)
    for name, fields in {
      "paper": {},
      "evidence": dict(rgb_evidence="geometry"),
      "composite": dict(composite="covisible"),
      "full": dict(rgb_evidence="geometry", composite="covisible"),
    }.items()
  }


def test_rgb_evidence_is_the_render_on_valid_patches_and_queries_the_rest(steps):
  out = steps["evidence"]
  sim = tiny_sim.tiny_simulator()
  vocab, cond, sp = sim.vocab, out.conditioning, out.prompt
  ev = rgb_evidence(cond, 16, SimulatorConfig().evidence_rule())
  valid = ev.patches
  assert valid.sum() >= cond.patch_valid(16, "rgb").sum()  # closing silhouette gaps only adds patches
  assert 0 < valid.sum() < vocab.num_patches  # camera and objects move: a partial render
  np.testing.assert_array_equal(sp.rgb_evidence, valid)
  assert not (sp.rgb_evidence & sp.rgb_query).any() and (sp.rgb_evidence | sp.rgb_query).all()
  assert sp.counts["rgb_sparse"] == valid.sum() and sp.counts["rgb_query"] == vocab.num_patches - valid.sum()
  np.testing.assert_array_equal(parse(vocab, sp.prompt.evidence.tokens).present[("rgb", 1)], valid)
  want = np.asarray(sim.codecs["rgb"].encode(ev.image[None]))[0]
  parsed = parse(vocab, sp.prompt.evidence.tokens)
  np.testing.assert_array_equal(parsed.codes[("rgb", 1)][valid], want[valid])
  # The output's codes keep the evidence where it was given.
  np.testing.assert_array_equal(out.rgb_codes[0][valid], want[valid])
  # Segment order: the render sits after the flow and before the target depth.
  names = [s[0] for s in sp.segments]
  assert names.index("flow") < names.index("rgb_sparse") < names.index("depth_sparse")
  # Only valid pixels of known motion are coloured.
  assert cond.rgb_valid.sum() > 0 and not cond.rgb[~cond.rgb_valid].any()
  assert not (cond.rgb_valid & ~cond.depth_valid).any()


def test_none_is_the_paper_prompt_bit_for_bit(steps, clip, first):
  out = steps["paper"]
  assert out.conditioning.rgb is None and out.prompt.counts["rgb_sparse"] == 0
  assert out.prompt.rgb_query.all() and not out.prompt.rgb_evidence.any()
  # step_prompt without the new arguments (the paper's call) gives the same tokens.
  sim = tiny_sim.tiny_simulator()
  prep = sim.prepare(first, clip.poses[1], clip.motions(0, 1), key=5)
  np.testing.assert_array_equal(prep.prompt.prompt.evidence.tokens, out.prompt.prompt.evidence.tokens)
  np.testing.assert_array_equal(prep.prompt.prompt.query.tokens, out.prompt.prompt.query.tokens)
  vocab, cond = sim.vocab, prep.conditioning
  codes = lambda m, x: np.asarray(sim.codecs[m].encode(np.asarray(x, np.float32)))
  rng = lambda: np.random.default_rng(0)
  kw = dict(
    rgb_context=codes("rgb", first.rgb[None])[0],
    depth_context=codes("depth", first.depth[None, ..., None])[0],
    depth_sparse=codes("depth", cond.depth[None, ..., None])[0],
    depth_valid=cond.patch_valid(16, "depth"),
    flow=codes("flow", cond.flow[None])[0],
    flow_valid=cond.patch_valid(16, "flow"),
  )
  layout = SlotLayout.for_step(vocab, False)
  a = step_prompt(vocab, rng(), layout, **kw)
  b = step_prompt(vocab, rng(), layout, **kw, rgb_sparse=None, rgb_valid=None)
  np.testing.assert_array_equal(a.prompt.evidence.tokens, b.prompt.evidence.tokens)
  np.testing.assert_array_equal(a.prompt.query.tokens, b.prompt.query.tokens)


def test_composite_takes_gammas_pixels_where_it_sees_and_psis_elsewhere(steps):
  paper, comp = steps["paper"], steps["composite"]
  cond = comp.conditioning
  # Same prompt as the paper pathway (the composite changes only the readout): same samples.
  np.testing.assert_array_equal(paper.rgb_codes, comp.rgb_codes)
  ev = rgb_evidence(cond, 16, SimulatorConfig().evidence_rule())
  assert (ev.pixels >= cond.rgb_valid).all()
  np.testing.assert_array_equal(ev.image[cond.rgb_valid], cond.rgb[cond.rgb_valid])
  w = composite_weight(ev.pixels, SimulatorConfig().composite_blend)
  inner, outside = w == 1, ~ev.pixels
  assert inner.any() and outside.any()
  np.testing.assert_allclose(comp.rgb[0][inner], ev.image[inner], atol=1e-6)
  np.testing.assert_array_equal(comp.rgb[0][outside], paper.rgb[0][outside])
  seam = (w > 0) & (w < 1)
  assert seam.any()
  lo = np.minimum(paper.rgb[0], ev.image)[seam] - 1e-6
  hi = np.maximum(paper.rgb[0], ev.image)[seam] + 1e-6
  assert np.all((comp.rgb[0][seam] >= lo) & (comp.rgb[0][seam] <= hi))


def test_composite_weight_ramps_inside_the_valid_region():
  valid = np.zeros((9, 9), bool)
  valid[:, 3:] = True
  w = composite_weight(valid, blend=2.0)
  assert (w[:, :3] == 0).all() and (w[:, 6:] == 1).all()
  np.testing.assert_allclose(w[0, 3:6], [1 / 3, 2 / 3, 1.0], atol=1e-6)
  np.testing.assert_array_equal(composite_weight(valid, 0.0), valid.astype(np.float32))
  out = composite(np.zeros((2, 9, 9, 3)), np.ones((9, 9, 3)), w)
  assert out.shape == (2, 9, 9, 3)
  np.testing.assert_allclose(out[1, ..., 0], w)


def test_rollout_memory_colours_targets_from_every_frame(clip, first):
  sim = _sim(rgb_evidence="geometry", composite="covisible")
  run = sim.start(first)
  out1 = run.step(clip.poses[1], clip.motions(0, 1), key=1)
  out2 = run.step(clip.poses[2], clip.motions(1, 2), key=2)
  assert out1.conditioning.rgb is not None and out2.conditioning.rgb is not None
  rule = sim.config.evidence_rule()
  assert out2.prompt.counts["rgb_sparse"] == rgb_evidence(out2.conditioning, 16, rule).patches.sum()
  assert out2.prompt.counts["rgb_anchor"] == sim.vocab.num_patches  # the anchored three-slot step
  assert run.memory.frames == 3


def test_partial_dynamics_uses_the_evidence_where_motion_is_known(clip, first):
  pd = PartialDynamics(_sim(rgb_evidence="geometry"))
  known = {0: np.eye(4)}  # only the background's motion is given
  out = pd.step(first, clip.poses[1], known, key=0)
  cond, pp = out.conditioning, out.prompt
  valid = rgb_evidence(cond, 16, pd.sim.config.evidence_rule()).patches
  np.testing.assert_array_equal(pp.rgb_evidence, valid)
  assert pp.counts["rgb_sparse"] + pp.counts["rgb_query"] == pd.sim.vocab.num_patches
  # Objects of unknown motion get no colour.
  objects = np.isin(cond.hit_label, [l for l in np.unique(first.seg) if l != 0])
  assert not cond.rgb_valid[objects].any()


def test_bad_settings_are_clear_errors(clip, first):
  with pytest.raises(ValueError, match="rgb_evidence"):
    SimulatorConfig(rgb_evidence="pixels")
  with pytest.raises(ValueError, match="composite"):
    SimulatorConfig(composite="all")
  sim = _sim(rgb_evidence="geometry")
  no_rgb = tiny_sim.tiny_simulator().condition(first, clip.poses[1], clip.motions(0, 1))
  with pytest.raises(ValueError, match="rendered RGB"):
    sim.step(first, clip.poses[1], clip.motions(0, 1), conditioning=no_rgb)


def test_evidence_rule_closes_silhouette_gaps_only():
  from geometry import Conditioning, EvidenceRule

  h = w = 32
  valid = np.ones((h, w), bool)
  valid[:, 15] = False  # a one-pixel gap (a silhouette)
  valid[20:, 20:] = False  # a large hole (disocclusion)
  rgb = np.where(valid[..., None], 0.5, 0.0).astype(np.float32)
  depth = np.where(valid, 2.0, 0.0).astype(np.float32)
  depth[:, 16:] = 3.0 * valid[:, 16:]  # a depth step at the gap
  cond = Conditioning(
    np.zeros((h, w, 2), np.float32),
    np.zeros((h, w), bool),
    depth,
    valid,
    np.zeros((h, w), np.int8),
    np.zeros((h, w), np.int64),
    rgb,
    valid,
  )
  ev = rgb_evidence(cond, 16, EvidenceRule(gap_px=1))
  assert ev.pixels[:, 15].all() and not ev.pixels[21:, 21:].any()  # the gap closes, the hole stays
  assert ev.patches.tolist() == [[True, True], [True, False]]
  np.testing.assert_allclose(ev.image[:10, 15], 0.5)  # the gap takes its neighbours' colour
  # The paper-strict rule: every pixel coloured, no depth step (Conditioning.patch_valid's).
  strict = rgb_evidence(cond, 16, EvidenceRule(gap_px=0, max_depth_jump=0.05))
  np.testing.assert_array_equal(strict.patches, cond.patch_valid(16, "rgb"))
  assert strict.patches.tolist() == [[False, True], [False, False]]  # the gap's patches are out
  # With a depth-step test, a step inside a patch refuses it even when every pixel is coloured.
  depth[:, 4:] = depth[:, 4:] * 1.5
  stepped = rgb_evidence(cond, 16, EvidenceRule(gap_px=1, max_depth_jump=0.05))
  assert not stepped.patches[:, 0].any() and stepped.patches[0, 1]


def test_amodal_completion_gives_the_rest_of_the_view_as_evidence(first):
  from p3sim_jax.simulator.amodal import amodal_step

  pd = PartialDynamics(_sim(rgb_evidence="geometry", composite="covisible"))
  label = int(np.bincount(first.seg.ravel())[1:].argmax() + 1)  # the largest object
  out = amodal_step(pd, first, label, key=2)
  g = pd.sim.vocab.grid
  touching = out.removed.reshape(g, 16, g, 16).any(axis=(1, 3))
  ev = out.step.prompt.rgb_evidence
  # Same view: every patch off the object is given; none showing the object is.
  assert ev.any() and not (ev & touching).any()
  # The composite keeps the source where Gamma re-renders it; what was behind the object is Psi's.
  rendered = rgb_evidence(out.step.conditioning, 16, pd.sim.config.evidence_rule()).pixels
  assert not (rendered & out.removed).any()


def test_multi_view_predictor_colours_from_every_view(clip):
  from p3sim_jax.eval.items import PredictorInput
  from p3sim_jax.simulator.predictor import SimulatorPredictor

  sim = _sim(rgb_evidence="geometry", composite="covisible")
  inp = PredictorInput(
    "static/a", clip.rgb[:2], clip.poses[:2], clip.K, clip.poses[2], clip.depth[:2], clip.seg[0], None
  )
  pred = SimulatorPredictor(sim).predict(inp)  # the memory of both views, with their colour
  assert pred.rgb.shape == clip.rgb[0].shape and np.isfinite(pred.rgb).all()
