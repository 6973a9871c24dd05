"""What lies behind Gamma's hidden space, and the composite that shows it
(geometry.conditioning.BeyondHidden; SimulatorConfig.composite="observed", hidden_gate_tol).

Gamma marks a target pixel invalid when its ray meets an object's undersurface first: the
unseen volume behind what the source saw might hold more of the object. BeyondHidden renders
the observed surfaces alone there; against the clip's true next frame it is the true surface
on most such pixels. The "observed" composite shows it wherever Gamma has it, or with a gate
exactly where a sample's depth agrees with it; without it the composite is the covisible one.
"""

import numpy as np
import pytest
from scipy import ndimage

from geometry import SceneMemory, geometrize, rgb_evidence
from geometry.conditioning import HIT_UNDERSURFACE, BeyondHidden
from p3sim_jax.simulator import SimulatorConfig
from p3sim_jax.simulator.composite import composite, composite_weight, covisible_composite, hidden_gate
from tests.fixtures import tiny_sim


@pytest.fixture(scope="module")
def clip():
  return tiny_sim.joint_clip()


@pytest.fixture(scope="module")
def cond(clip):
  motions = clip.motions(0, 1)
  return geometrize(
    clip.depth[0], clip.K, clip.poses[0], clip.poses[1], clip.seg[0], motions, rgb=clip.rgb[0], beyond_hidden=True
  )


def test_beyond_hidden_is_the_true_surface_where_the_hidden_space_is_empty(clip, cond):
  b = cond.beyond
  assert b.valid.any()
  assert not (b.valid & (cond.hit_kind != HIT_UNDERSURFACE)).any()  # only behind hidden first hits
  assert not (b.valid & cond.depth_valid).any()
  assert (b.depth[b.valid] > 0).all() and not b.depth[~b.valid].any() and not b.rgb[~b.valid].any()
  truth_depth, truth_rgb = clip.depth[1], clip.rgb[1]
  close = np.abs(b.depth - truth_depth) <= 0.03 * truth_depth
  assert close[b.valid].mean() > 0.5  # most of the hidden space the target ray crosses is empty
  err = np.abs(b.rgb - truth_rgb).mean(-1)
  assert np.median(err[b.valid & close]) < 0.1


def test_beyond_hidden_is_asked_for_and_needs_colour(clip, cond):
  plain = geometrize(
    clip.depth[0], clip.K, clip.poses[0], clip.poses[1], clip.seg[0], clip.motions(0, 1), rgb=clip.rgb[0]
  )
  assert plain.beyond is None
  np.testing.assert_array_equal(plain.rgb, cond.rgb)
  np.testing.assert_array_equal(plain.depth, cond.depth)
  with pytest.raises(ValueError, match="needs the source rgb"):
    geometrize(clip.depth[0], clip.K, clip.poses[0], clip.poses[1], beyond_hidden=True)
  memory = SceneMemory()
  memory.integrate(clip.depth[0], clip.K, clip.poses[0], clip.seg[0], None)
  with pytest.raises(ValueError, match="integrate frames with rgb"):
    memory.geometrize(clip.poses[1], clip.motions(0, 1), beyond_hidden=True)


def test_the_memory_renders_beyond_hidden_space_too(clip):
  memory = SceneMemory()
  memory.integrate(clip.depth[0], clip.K, clip.poses[0], clip.seg[0], None, rgb=clip.rgb[0])
  c = memory.geometrize(clip.poses[1], clip.motions(0, 1), beyond_hidden=True)
  assert c.beyond.valid.any() and not (c.beyond.valid & (c.hit_kind != HIT_UNDERSURFACE)).any()


def _beyond(h=8, w=8):
  valid = np.zeros((h, w), bool)
  valid[2:6, 2:6] = True
  depth = np.where(valid, 2.0, 0.0).astype(np.float32)
  rgb = np.where(valid[..., None], np.float32(0.9), np.float32(0.0)).astype(np.float32) * np.ones(3, np.float32)
  return BeyondHidden(depth, rgb, valid)


def test_hidden_gate_takes_the_pixels_whose_depth_agrees():
  b = _beyond()
  depth = np.full((8, 8), 2.05)
  depth[2:4, 2:6] = 1.5  # Psi puts something in front here
  gate = hidden_gate(depth, b, 0.05)
  want = b.valid.copy()
  want[2:4, 2:6] = False
  np.testing.assert_array_equal(gate, want)
  assert not hidden_gate(depth, b, 0.01).any()


def test_observed_composite_shows_the_surface_behind_everywhere_or_where_depth_agrees():
  b = _beyond()
  psi = np.full((2, 8, 8, 3), 0.2, np.float32)
  gamma = np.full((8, 8, 3), 0.5, np.float32)
  pixels = np.zeros((8, 8), bool)
  pixels[:, 6:] = True
  depth = np.stack([np.full((8, 8), 2.0), np.full((8, 8), 1.0)])  # sample 1: something in front
  plain = covisible_composite(psi, depth, gamma, pixels, None, blend=0.0)
  np.testing.assert_array_equal(plain, composite(psi, gamma, composite_weight(pixels, 0.0)))
  always = covisible_composite(psi, depth, gamma, pixels, b, blend=0.0, gate_tol=0.0)
  gated = covisible_composite(psi, depth, gamma, pixels, b, blend=0.0, gate_tol=0.05)
  for out in (always, gated):
    np.testing.assert_allclose(out[0][b.valid], 0.9)
    np.testing.assert_array_equal(out[0][~b.valid], plain[0][~b.valid])
  np.testing.assert_allclose(always[1][b.valid], 0.9)
  np.testing.assert_array_equal(gated[1], plain[1])  # its depth says something stands in front


def test_the_simulator_gates_with_each_samples_depth(clip):
  base = tiny_sim.tiny_simulator()
  fields = {**base.config.__dict__, "rgb_evidence": "geometry"}
  sims = {
    name: type(base)(base.sampler, base.vocab, base.codecs, SimulatorConfig(**{**fields, **f}))
    for name, f in {
      "covisible": dict(composite="covisible"),
      "observed": dict(composite="observed"),
      "gated": dict(composite="observed", hidden_gate_tol=1.0),  # an untrained Psi: only a wide gate opens
    }.items()
  }
  first = tiny_sim.first_frame(clip)
  args = (first, clip.poses[1], clip.motions(0, 1))
  out = {k: sim.step(*args, key=6, num_samples=2) for k, sim in sims.items()}
  off = out["covisible"]
  assert off.conditioning.beyond is None and out["observed"].conditioning.beyond is not None
  b = out["observed"].conditioning.beyond
  pixels = rgb_evidence(out["observed"].conditioning, 16, SimulatorConfig().evidence_rule()).pixels
  for name, on in out.items():
    np.testing.assert_array_equal(off.rgb_codes, on.rgb_codes)
    np.testing.assert_array_equal(off.depth, on.depth)
    for s in range(2):
      shows = (b.valid if name == "observed" else hidden_gate(on.depth[s], b, 1.0)) & ~pixels
      changed = np.any(on.rgb[s] != off.rgb[s], axis=-1)
      if name == "covisible":
        assert not changed.any()
        continue
      assert shows.any()
      near = ndimage.binary_dilation(shows, iterations=2)  # the seam's blend reaches 1-2 px
      assert changed.any() and not changed[~near].any()
      inner = ndimage.binary_erosion(shows, iterations=2)
      np.testing.assert_allclose(on.rgb[s][inner], b.rgb[inner], atol=1e-6)
  with pytest.raises(ValueError, match="hidden_gate_tol"):
    SimulatorConfig(composite="covisible", hidden_gate_tol=0.05)
  with pytest.raises(ValueError, match="hidden_gate_tol"):
    SimulatorConfig(composite="observed", hidden_gate_tol=-1.0)
