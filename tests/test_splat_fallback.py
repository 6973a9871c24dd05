"""The composite's point-splat fallback (SimulatorConfig.composite_fallback="splat";
geometry.splat_fallback, pasted by p3sim_jax.simulator.composite.with_splat_fallback).

Along silhouettes Gamma's meshes leave covisible target pixels uncoloured (the triangles
across the depth edge are dropped); the source's forward point splat lands there. Against the
clip's true next frame the splat's colour beats the nearest rendered colour on those pixels;
it never adds a pixel the composite already shows, never one whose first hit is an object of
unknown motion, never carries such an object's source pixels, and never shows through an
observed surface at another depth. The composite also takes it on the silhouette gaps the
evidence rule closes with the nearest rendered colour; Gamma's own colours stay.
"""

import dataclasses

import numpy as np
import pytest

from geometry import EvidenceRule, geometrize, rgb_evidence
from geometry.conditioning import HIT_NOTHING, HIT_SURFACE, HIT_UNDERSURFACE, HIT_UNKNOWN_SURFACE
from geometry.splat_fallback import splat_fallback as _splat_fallback
from p3sim_jax.simulator import SimulatorConfig
from p3sim_jax.simulator.composite import with_splat_fallback
from p3sim_jax.simulator.frame import Frame, compose_motions
from tests.fixtures import tiny_sim


@pytest.fixture(scope="module")
def clip():
  return tiny_sim.joint_clip()


def _gamma(clip, motions):
  cond = geometrize(
    clip.depth[0], clip.K, clip.poses[0], clip.poses[1], clip.seg[0], motions, rgb=clip.rgb[0], beyond_hidden=True
  )
  ev = rgb_evidence(cond, 16, EvidenceRule())
  return cond, ev, ev.pixels | cond.beyond.valid


def _source(clip, rgb=None):
  return Frame(clip.rgb[0] if rgb is None else rgb, clip.depth[0], clip.K, clip.poses[0], clip.seg[0])


def splat_fallback(source, target_pose, motions, cond, shown, beyond=None):
  return _splat_fallback(
    source.rgb, source.depth, source.K, source.pose, source.seg, target_pose, motions, cond, shown, beyond
  )


def _psnr(a, b):
  return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


def test_fallback_colours_the_silhouette_pixels_better_than_the_nearest_rendered_colour(clip):
  motions = clip.motions(0, 1)
  cond, ev, shown = _gamma(clip, motions)
  pixels, splat, _ = splat_fallback(_source(clip), clip.poses[1], motions, cond, shown)
  assert 0.01 * pixels.size < pixels.sum() < 0.1 * pixels.size  # a seam's worth, not the holes
  assert not (pixels & shown).any()
  assert set(np.unique(cond.hit_kind[pixels])) <= {HIT_NOTHING, HIT_SURFACE, HIT_UNDERSURFACE}
  truth = clip.rgb[1]
  fallback, nearest = _psnr(splat[pixels], truth[pixels]), _psnr(ev.image[pixels], truth[pixels])
  assert fallback > 22.0 and fallback > nearest + 2.0, (fallback, nearest)


def test_the_composite_also_splats_the_silhouette_gaps_the_evidence_rule_closes(clip):
  motions = clip.motions(0, 1)
  cond, ev, _ = _gamma(clip, motions)
  seen = cond.rgb_valid | cond.beyond.valid  # what Gamma itself colours
  pixels, splat, _ = splat_fallback(_source(clip), clip.poses[1], motions, cond, seen, cond.beyond)
  image, composited, shown_depth = with_splat_fallback(ev.image, ev.pixels, cond, _source(clip), clip.poses[1], motions)
  np.testing.assert_array_equal(composited, ev.pixels | pixels)
  # the shown surface's depth: the splat's where it fills (a surface in front of the camera), Gamma's elsewhere
  assert np.all(shown_depth[pixels] > 0)
  np.testing.assert_array_equal(shown_depth[~pixels], cond.depth[~pixels])
  agree = pixels & (cond.hit_kind == HIT_SURFACE)
  np.testing.assert_allclose(shown_depth[agree], cond.depth[agree], rtol=0.031)  # within the splat rule's 3%
  np.testing.assert_array_equal(image[pixels], splat[pixels])
  np.testing.assert_array_equal(image[~pixels], ev.image[~pixels])
  np.testing.assert_array_equal(image[cond.rgb_valid], ev.image[cond.rgb_valid])  # Gamma's own colours stay
  # The closed gaps (evidence pixels Gamma does not colour) take the splat where it lands:
  # closer to the truth than their nearest rendered colour, often the far side of the edge.
  gaps = pixels & ev.pixels & ~cond.rgb_valid
  assert gaps.sum() >= 20
  truth = clip.rgb[1]
  assert _psnr(splat[gaps], truth[gaps]) > _psnr(ev.image[gaps], truth[gaps]) + 2.0


@pytest.mark.parametrize("label", [2, 5])
def test_an_object_of_unknown_motion_is_never_splatted(clip, label):
  motions = {k: v for k, v in clip.motions(0, 1).items() if k != label}
  cond, _, shown = _gamma(clip, motions)
  rgb = clip.rgb[0].copy()
  rgb[clip.seg[0] == label] = np.nan  # any splat of the object's own pixels would carry NaN
  pixels, splat, _ = splat_fallback(_source(clip, rgb), clip.poses[1], motions, cond, shown)
  assert pixels.any() and np.isfinite(splat[pixels]).all()
  assert not (cond.hit_kind[pixels] == HIT_UNKNOWN_SURFACE).any()
  # The control: with its motion given the same object does land on fallback pixels.
  pixels, splat, _ = splat_fallback(_source(clip, rgb), clip.poses[1], clip.motions(0, 1), cond, shown)
  assert (~np.isfinite(splat[pixels])).any()


def test_a_splat_in_front_of_the_surface_behind_hidden_space_replaces_it(clip):
  motions = clip.motions(0, 2)
  cond = geometrize(
    clip.depth[0], clip.K, clip.poses[0], clip.poses[2], clip.seg[0], motions, rgb=clip.rgb[0], beyond_hidden=True
  )
  seen = cond.rgb_valid | cond.beyond.valid
  plain, _, _ = splat_fallback(_source(clip), clip.poses[2], motions, cond, seen)
  pixels, splat, _ = splat_fallback(_source(clip), clip.poses[2], motions, cond, seen, cond.beyond)
  assert not (plain & ~pixels).any()
  front = pixels & ~plain
  assert front.sum() >= 10 and not (front & ~cond.beyond.valid).any()
  from geometry.forward_warp import forward_warp

  w = forward_warp(
    clip.rgb[0][None], clip.depth[0][None], clip.K, clip.poses[0][None], clip.poses[2], clip.seg[0], motions
  )
  assert np.all(w.depth[front] < 0.97 * cond.beyond.depth[front])
  truth = clip.rgb[2]  # the surface behind was the wrong answer there: the observed point in front is seen
  assert _psnr(splat[front], truth[front]) > _psnr(cond.beyond.rgb[front], truth[front]) + 5.0


def test_a_splat_never_shows_through_a_surface_at_another_depth(clip):
  motions = clip.motions(0, 1)
  cond, _, shown = _gamma(clip, motions)
  pixels, _, _ = splat_fallback(_source(clip), clip.poses[1], motions, cond, shown)
  empty = pixels & (cond.hit_kind == HIT_NOTHING)
  assert empty.sum() >= 20
  near, far = np.zeros_like(empty), np.zeros_like(empty)
  rows, cols = np.nonzero(empty)
  near[rows[::2], cols[::2]], far[rows[1::2], cols[1::2]] = True, True
  # Pretend Gamma resolved a surface on those pixels: at half the splat's depth on `near`
  # (the splat lies behind it), at the splat's own depth on `far` (it is that surface).
  from geometry.forward_warp import forward_warp

  w = forward_warp(
    clip.rgb[0][None], clip.depth[0][None], clip.K, clip.poses[0][None], clip.poses[1], clip.seg[0], motions
  )
  kind = np.where(near | far, HIT_SURFACE, cond.hit_kind).astype(cond.hit_kind.dtype)
  depth = np.where(near, 0.5 * w.depth, np.where(far, w.depth, cond.depth)).astype(cond.depth.dtype)
  moved = dataclasses.replace(cond, hit_kind=kind, depth=depth)
  again, _, _ = splat_fallback(_source(clip), clip.poses[1], motions, moved, shown)
  assert not (again & near).any() and (again & far).sum() == far.sum()
  np.testing.assert_array_equal(again & ~(near | far), pixels & ~(near | far))


def test_the_fallback_needs_a_composite():
  assert SimulatorConfig().composite_fallback == "none"
  SimulatorConfig(composite="covisible", composite_fallback="splat")
  with pytest.raises(ValueError, match="composite_fallback"):
    SimulatorConfig(composite_fallback="splat")
  with pytest.raises(ValueError, match="composite_fallback"):
    SimulatorConfig(composite="observed", composite_fallback="mesh")


def test_the_simulator_adds_the_splat_exactly_on_the_fallback_pixels(clip):
  base = tiny_sim.tiny_simulator()
  fields = {**base.config.__dict__, "rgb_evidence": "geometry", "composite": "observed", "composite_blend": 0.0}
  sim = lambda **f: type(base)(base.sampler, base.vocab, base.codecs, SimulatorConfig(**{**fields, **f}))
  first, motions = tiny_sim.first_frame(clip), clip.motions(0, 1)
  off = sim().step(first, clip.poses[1], motions, key=6)
  on = sim(composite_fallback="splat").step(first, clip.poses[1], motions, key=6)
  np.testing.assert_array_equal(off.rgb_codes, on.rgb_codes)  # the prompt is unchanged
  cond = on.conditioning
  ev = rgb_evidence(cond, 16, SimulatorConfig().evidence_rule())
  pixels, splat, _ = splat_fallback(
    first, clip.poses[1], motions, cond, cond.rgb_valid | cond.beyond.valid, cond.beyond
  )
  assert (pixels & ~ev.pixels).any() and (pixels & ev.pixels).any()  # Psi's pixels and closed gaps
  np.testing.assert_allclose(on.rgb[0][pixels], splat[pixels], atol=1e-6)
  np.testing.assert_array_equal(on.rgb[0][~pixels], off.rgb[0][~pixels])


def test_a_rollout_splats_its_observed_first_frame_with_the_motions_since(clip):
  base = tiny_sim.tiny_simulator()
  fields = {**base.config.__dict__, "rgb_evidence": "geometry", "composite": "observed", "composite_fallback": "splat"}
  sim = type(base)(base.sampler, base.vocab, base.codecs, SimulatorConfig(**fields))
  first = tiny_sim.first_frame(clip)
  run = sim.start(first)
  step1 = run.next_item(clip.poses[1], clip.motions(0, 1))
  assert step1.observation.frame is run.frames[0] and step1.source is run.frames[0]
  run.step(clip.poses[1], clip.motions(0, 1), key=3)
  step2 = run.next_item(clip.poses[2], clip.motions(1, 2))
  assert step2.source is run.frames[1] and step2.observation.frame is run.frames[0]  # frame 1 is Psi's
  want = clip.motions(0, 2)
  assert sorted(step2.observation.motions) == sorted(want)
  for label, m in want.items():
    np.testing.assert_allclose(step2.observation.motions[label], m, atol=1e-9)
  with pytest.raises(ValueError, match="observation"):
    sim.step_many([dataclasses.replace(step2, observation=first)])


def test_composed_motions_are_known_only_where_both_spans_know_them():
  a, b = np.eye(4), np.eye(4)
  a[:3, 3], b[:3, 3] = (1.0, 0.0, 0.0), (0.0, 2.0, 0.0)
  assert compose_motions(None, None) is None
  assert compose_motions({1: a}, None) == {1: a}
  assert sorted(compose_motions(None, {1: a, 2: b})) == [1, 2]
  both = compose_motions({1: a, 2: a}, {1: b, 3: b})
  assert sorted(both) == [1]  # 2 is unknown in the later span, 3 in the earlier
  np.testing.assert_allclose(both[1][:3, 3], (1.0, 2.0, 0.0))
