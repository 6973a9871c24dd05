"""Colour carried along Psi's sampled flow (geometry.forward_warp.flow_warp and
p3sim_jax.simulator.composite.carry_unknown; SimulatorConfig.carry_unknown).

flow_warp moves the selected source pixels by their flow (whole-pixel shifts land exactly,
the nearer of two pixels that land together wins, unselected pixels leave holes);
carry_unknown pastes the carried pixels over Psi's unless Gamma renders a nearer surface
there; partial dynamics does it with each sample's own flow, and leaves it off by default.
"""

import numpy as np
import pytest

from geometry import geometrize
from geometry.forward_warp import flow_warp, forward_warp
from geometry.rgb_evidence import close_gaps
from p3sim_jax.simulator import SimulatorConfig
from p3sim_jax.simulator.composite import carry_unknown, composited_surface
from p3sim_jax.simulator.fill import snap_static
from p3sim_jax.simulator.partial import PartialDynamics
from tests.fixtures import tiny_sim

H = W = 16


def _image(seed=0):
  rng = np.random.default_rng(seed)
  return rng.uniform(0, 1, (H, W, 3)).astype(np.float32), rng.uniform(1, 2, (H, W)).astype(np.float32)


def test_flow_warp_moves_selected_pixels_by_their_flow():
  rgb, depth = _image()
  select = np.zeros((H, W), bool)
  select[4:8, 2:6] = True
  flow = np.zeros((H, W, 2), np.float32)
  flow[..., 0], flow[..., 1] = 3.0, 2.0
  out = flow_warp(rgb, depth, flow, select)
  np.testing.assert_allclose(out.rgb[6:10, 5:9], rgb[4:8, 2:6], atol=1e-6)
  np.testing.assert_allclose(out.depth[6:10, 5:9], depth[4:8, 2:6], atol=1e-6)
  landed = np.zeros((H, W), bool)
  landed[6:10, 5:9] = True
  np.testing.assert_array_equal(~out.holes, landed)
  # Zero flow on every pixel: the source itself.
  same = flow_warp(rgb, depth, np.zeros((H, W, 2), np.float32))
  np.testing.assert_allclose(same.rgb, rgb, atol=1e-6)
  assert not same.holes.any()


def test_flow_warp_keeps_the_nearer_pixel():
  rgb, depth = _image(1)
  depth[5, 5], depth[5, 9] = 1.0, 3.0
  flow = np.zeros((H, W, 2), np.float32)
  flow[5, 9, 0] = -4.0  # the far pixel lands on the near one
  select = np.zeros((H, W), bool)
  select[5, 5] = select[5, 9] = True
  out = flow_warp(rgb, depth, flow, select)
  np.testing.assert_allclose(out.rgb[5, 5], rgb[5, 5], atol=1e-6)
  depth[5, 9] = 0.5  # now it is the nearer one
  np.testing.assert_allclose(flow_warp(rgb, depth, flow, select).rgb[5, 5], rgb[5, 9], atol=1e-6)


def test_flow_warp_agrees_with_the_forward_warp_on_a_rigid_move():
  clip = tiny_sim.joint_clip()
  rgb, depth, seg = clip.rgb[0], clip.depth[0], clip.seg[0]
  ref = forward_warp(rgb, depth, clip.K, clip.poses[0], clip.poses[1], seg=seg, motions=clip.motions(0, 1))
  cond = geometrize(depth, clip.K, clip.poses[0], clip.poses[1], seg=seg, motions=clip.motions(0, 1))
  out = flow_warp(rgb, depth, cond.flow, select=cond.flow_valid)
  both = ~ref.holes & ~out.holes
  assert both.mean() > 0.8
  assert np.abs(out.rgb - ref.rgb)[both].mean() < 0.02


def test_flow_warp_rejects_bad_shapes():
  rgb, depth = _image()
  with pytest.raises(ValueError, match="flow_warp"):
    flow_warp(rgb, depth, np.zeros((H, W, 3)))


def test_carry_unknown_pastes_where_carried_pixels_land_unless_gamma_is_nearer():
  rgb, depth = _image(2)
  psi = np.full((2, H, W, 3), 0.5, np.float32)
  unknown = np.zeros((H, W), bool)
  unknown[2:6, 2:6] = True
  flows = np.zeros((2, H, W, 2), np.float32)
  flows[1, ..., 0] = 4.0  # sample 1 predicts a move 4 px to the right
  gamma_pixels = np.zeros((H, W), bool)
  gamma_depth = np.zeros((H, W), np.float32)
  gamma_pixels[2:6, 2:4], gamma_depth[2:6, 2:4] = True, 0.1  # a nearer known surface
  out = carry_unknown(psi, rgb, depth, flows, unknown, gamma_depth, gamma_pixels, blend=0.0)
  np.testing.assert_allclose(out[0, 2:6, 4:6], rgb[2:6, 4:6], atol=1e-6)  # carried, Gamma absent
  np.testing.assert_array_equal(out[0, 2:6, 2:4], psi[0, 2:6, 2:4])  # Gamma's nearer surface wins
  np.testing.assert_allclose(out[1, 2:6, 6:10], rgb[2:6, 2:6], atol=1e-6)  # each sample its own flow
  np.testing.assert_array_equal(out[1, 2:6, 2:6], psi[1, 2:6, 2:6])
  gamma_depth[2:6, 2:4] = 5.0  # Gamma's surface is behind the carried pixels: they win
  out = carry_unknown(psi, rgb, depth, flows, unknown, gamma_depth, gamma_pixels, blend=0.0)
  np.testing.assert_allclose(out[0, 2:6, 2:4], rgb[2:6, 2:4], atol=1e-6)
  keep = np.ones((H, W), bool)
  keep[2:6, 2:6] = False
  np.testing.assert_array_equal(out[0][keep], psi[0][keep])


def test_carry_unknown_closes_cracks_between_carried_pixels():
  rgb, depth = _image(3)
  psi = np.full((1, H, W, 3), 0.5, np.float32)
  unknown = np.zeros((H, W), bool)
  unknown[4:10, 4:10] = True
  flows = np.zeros((1, H, W, 2), np.float32)
  flows[0, :, 7:, 0] = 1.0  # the right half moves one pixel: a one-pixel crack at column 7
  none = np.zeros((H, W), bool)
  assert flow_warp(rgb, depth, flows[0], unknown).holes[4:10, 7].all()
  out = carry_unknown(psi, rgb, depth, flows, unknown, np.zeros((H, W)), none, blend=0.0, gap_px=1)
  np.testing.assert_allclose(out[0, 4:10, 7], rgb[4:10, 6], atol=1e-6)  # nearest carried colour
  open_crack = carry_unknown(psi, rgb, depth, flows, unknown, np.zeros((H, W)), none, blend=0.0, gap_px=0)
  np.testing.assert_array_equal(open_crack[0, 4:10, 7], psi[0, 4:10, 7])


def test_partial_dynamics_carries_unknown_pixels_along_its_sampled_flow():
  clip = tiny_sim.joint_clip()
  first = tiny_sim.first_frame(clip)
  base = tiny_sim.tiny_simulator()
  motions = clip.motions(0, 1)
  labels = sorted(k for k in motions if k != 0)
  known = {0: motions[0], labels[0]: motions[labels[0]]}
  outs = {}
  for carry in (False, True):
    cfg = SimulatorConfig(**{**base.config.__dict__, "composite": "covisible", "carry_unknown": carry})
    sim = type(base)(base.sampler, base.vocab, base.codecs, cfg)
    outs[carry] = PartialDynamics(sim).step(first, clip.poses[1], known, key=1)
  off, on = outs[False], outs[True]
  np.testing.assert_array_equal(off.flow, on.flow)  # the same draws
  unknown = ~on.flow_known
  assert unknown.any()
  carried = flow_warp(first.rgb, first.depth, on.flow[0], select=unknown)
  landed = close_gaps(~carried.holes, base.config.rgb_gap_px)  # with the cracks between them
  assert landed.any()
  changed = np.any(np.abs(on.rgb[0] - off.rgb[0]) > 1e-6, axis=-1)
  assert changed.any() and not changed[~landed].any()  # pasted only where carried pixels land
  with pytest.raises(ValueError, match="carry_unknown"):
    SimulatorConfig(carry_unknown=True)


def test_snap_static_zeroes_the_patches_drawn_as_the_zero_fields_code():
  flow = np.full((2, 8, 8, 2), 0.3, np.float32)  # the codec's decode: a fraction of a pixel off
  zero = np.zeros((2, 2, 2), np.int32)
  zero[..., 1] = 7
  grid = np.stack([zero, zero])
  grid[0, 0, 1, 0] = 3  # sample 0's top-right patch: another code (not static)
  grid[1, 1, 1, 1] = 5
  out = snap_static(flow, grid, zero, patch=4)
  expect = np.zeros_like(flow)
  expect[0, 0:4, 4:8], expect[1, 4:8, 4:8] = 0.3, 0.3
  np.testing.assert_array_equal(out, expect)


def test_partial_dynamics_static_snap_zeroes_the_static_patches_psi_draws():
  clip = tiny_sim.joint_clip()
  first = tiny_sim.first_frame(clip)
  base = tiny_sim.tiny_simulator()
  known = {0: clip.motions(0, 1)[0]}
  off = PartialDynamics(base).step(first, clip.poses[1], known, key=1)
  grid = off.samples.code_grid(base.vocab, "flow", off.prompt.layout.target)
  patch = base.vocab.patch_size
  drawn = ~off.flow_known.reshape(grid.shape[1], patch, grid.shape[2], patch).all(axis=(1, 3))
  r, c = np.argwhere(drawn)[0]
  # A micro Psi seldom draws the zero field's exact codes: let the codec's zero field encode to
  # the codes it drew on one unknown-motion patch, so that patch is "static".
  cfg = SimulatorConfig(**{**base.config.__dict__, "flow_static_snap": True})
  sim = type(base)(base.sampler, base.vocab, base.codecs, cfg)
  real_encode = sim.encode

  def encode(modality, x):
    codes = real_encode(modality, x)
    if modality == "flow" and not np.any(x):
      codes[:] = grid[0, r, c]
    return codes

  sim.encode = encode
  on = PartialDynamics(sim).step(first, clip.poses[1], known, key=1)
  np.testing.assert_array_equal(on.samples.code_grid(base.vocab, "flow", on.prompt.layout.target), grid)
  static = np.all(grid[0] == grid[0, r, c], axis=-1) & drawn
  mask = np.repeat(np.repeat(static, patch, axis=0), patch, axis=1) & ~off.flow_known  # given flow stays
  assert np.any(off.flow[0][mask] != 0)  # the decode of those codes is not zero...
  np.testing.assert_array_equal(on.flow[0][mask], 0.0)  # ...their snapped flow is
  np.testing.assert_array_equal(on.flow[0][~mask], off.flow[0][~mask])


def test_carried_pixels_stay_behind_the_surface_the_composite_shows_behind_hidden_space():
  """The composite's surface behind hidden space (composite="observed") is a known surface too:
  a carried pixel farther away must not replace it, a nearer one does (composited_surface)."""
  from geometry.conditioning import BeyondHidden

  rgb, depth = _image(4)  # carried pixels at depth 1-2
  psi = np.full((1, H, W, 3), 0.5, np.float32)
  unknown = np.zeros((H, W), bool)
  unknown[2:6, 2:6] = True
  flows = np.zeros((1, H, W, 2), np.float32)
  render = np.zeros((H, W), bool)  # Gamma's render gives nothing here
  beyond_valid = np.zeros((H, W), bool)
  beyond_valid[2:6, 2:4] = True
  beyond = BeyondHidden(np.full((H, W), 0.5, np.float32), np.zeros((H, W, 3), np.float32), beyond_valid)
  shown, shown_depth = composited_surface(np.ones((1, H, W)), render, np.zeros((H, W)), beyond)
  np.testing.assert_array_equal(shown[0], beyond_valid)
  np.testing.assert_array_equal(shown_depth[0][beyond_valid], 0.5)
  out = carry_unknown(psi, rgb, depth, flows, unknown, shown_depth, shown, blend=0.0)
  np.testing.assert_array_equal(out[0, 2:6, 2:4], psi[0, 2:6, 2:4])  # the nearer shown surface stays
  np.testing.assert_allclose(out[0, 2:6, 4:6], rgb[2:6, 4:6], atol=1e-6)  # nothing shown: carried
  # Gamma's render alone (the rule before): the same pixels took the carried colour.
  before = carry_unknown(psi, rgb, depth, flows, unknown, np.zeros((H, W)), render, blend=0.0)
  np.testing.assert_allclose(before[0, 2:6, 2:4], rgb[2:6, 2:4], atol=1e-6)
  # A shown surface behind the carried pixels gives way to them.
  far = BeyondHidden(np.full((H, W), 9.0, np.float32), np.zeros((H, W, 3), np.float32), beyond_valid)
  shown, shown_depth = composited_surface(np.ones((1, H, W)), render, np.zeros((H, W)), far)
  out = carry_unknown(psi, rgb, depth, flows, unknown, shown_depth, shown, blend=0.0)
  np.testing.assert_allclose(out[0, 2:6, 2:4], rgb[2:6, 2:4], atol=1e-6)
