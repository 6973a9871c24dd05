"""The composite's seam side (SimulatorConfig.composite_seam; p3sim_jax.simulator.composite).

"inside" (SimulatorConfig's default; the configs use "outside") blends Gamma's edge pixels with Psi's; "outside"
keeps every rendered pixel exactly and blends the `blend` pixels beyond the edge, Psi's,
with the nearest rendered colour; an outside seam leaves protected pixels (an earlier
paste's) alone; blend 0 is a hard paste on either side.
"""

import numpy as np
import pytest

from p3sim_jax.simulator import SimulatorConfig
from p3sim_jax.simulator.composite import carry_unknown, outside_weight, seam_composite

H = W = 12


def _scene():
  rng = np.random.default_rng(0)
  psi = rng.uniform(0, 1, (2, H, W, 3)).astype(np.float32)
  image = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
  valid = np.zeros((H, W), bool)
  valid[3:9, 3:9] = True
  return psi, image, valid


def test_outside_seam_keeps_every_rendered_pixel_and_blends_psis_neighbours():
  psi, image, valid = _scene()
  out = seam_composite(psi, image, valid, blend=1.0, seam="outside")
  np.testing.assert_array_equal(out[:, valid], np.broadcast_to(image[valid], out[:, valid].shape))
  # The first pixel outside takes half its nearest rendered colour, the next none.
  np.testing.assert_allclose(out[:, 2, 5], 0.5 * psi[:, 2, 5] + 0.5 * image[3, 5], atol=1e-6)
  np.testing.assert_allclose(out[:, 9, 4], 0.5 * psi[:, 9, 4] + 0.5 * image[8, 4], atol=1e-6)
  far = outside_weight(valid, 1.0) == 0
  assert far.sum() == H * W - 8 * 8  # all but the 6x6 square and its 1 px ring (corners: sqrt(2) < 2)
  w = 1 - 2**0.5 / 2  # the corner's weight
  np.testing.assert_allclose(out[:, 2, 2], (1 - w) * psi[:, 2, 2] + w * image[3, 3], atol=1e-6)
  np.testing.assert_array_equal(out[:, far], psi[:, far])


def test_inside_seam_mixes_gammas_edge_pixels_and_leaves_psis_alone():
  psi, image, valid = _scene()
  out = seam_composite(psi, image, valid, blend=1.0, seam="inside")
  np.testing.assert_array_equal(out[:, ~valid], psi[:, ~valid])
  np.testing.assert_allclose(out[:, 3, 5], 0.5 * psi[:, 3, 5] + 0.5 * image[3, 5], atol=1e-6)
  np.testing.assert_allclose(out[:, 5, 5], np.broadcast_to(image[5, 5], (2, 3)), atol=1e-6)


def test_blend_zero_is_the_same_hard_paste_on_either_side():
  psi, image, valid = _scene()
  hard = np.where(valid[None, ..., None], image[None], psi)
  for seam in ("inside", "outside"):
    np.testing.assert_array_equal(seam_composite(psi, image, valid, 0.0, seam), hard)


def test_outside_seam_protects_an_earlier_paste():
  psi, image, valid = _scene()
  protect = np.zeros((H, W), bool)
  protect[2, :] = True  # observed pixels just above the pasted square
  out = seam_composite(psi, image, valid, 1.0, "outside", protect=protect)
  np.testing.assert_array_equal(out[:, 2], psi[:, 2])
  np.testing.assert_allclose(out[:, 9, 4], 0.5 * psi[:, 9, 4] + 0.5 * image[8, 4], atol=1e-6)


def test_carried_colour_never_bleeds_into_gammas_pixels():
  rng = np.random.default_rng(1)
  source_rgb = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
  source_depth = np.full((H, W), 2.0, np.float32)
  psi = np.full((1, H, W, 3), 0.5, np.float32)
  psi[0, :, 7:] = 0.9  # Gamma's pixels, already composited
  gamma_pixels = np.zeros((H, W), bool)
  gamma_pixels[:, 7:] = True
  gamma_depth = np.where(gamma_pixels, 1.0, 0.0).astype(np.float32)
  unknown = np.zeros((H, W), bool)
  unknown[3:9, 2:7] = True
  flows = np.zeros((1, H, W, 2), np.float32)
  out = carry_unknown(
    psi, source_rgb, source_depth, flows, unknown, gamma_depth, gamma_pixels, blend=1.0, seam="outside"
  )
  np.testing.assert_array_equal(out[0, :, 7:], psi[0, :, 7:])
  np.testing.assert_allclose(out[0, 3:9, 2:7], source_rgb[3:9, 2:7], atol=1e-6)
  np.testing.assert_allclose(out[0, 5, 1], 0.5 * 0.5 + 0.5 * source_rgb[5, 2], atol=1e-6)


def test_bad_seam_is_a_clear_error():
  psi, image, valid = _scene()
  with pytest.raises(ValueError, match="seam must be one of"):
    seam_composite(psi, image, valid, 1.0, "middle")
  with pytest.raises(ValueError, match="composite_seam must be one of"):
    SimulatorConfig(composite_seam="middle")
