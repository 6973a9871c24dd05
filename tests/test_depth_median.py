"""The median over Psi's decoded depth (SimulatorConfig.depth_median_px, fill.median_smoothed):
Gamma's exact depth and pixels without depth are kept, the codec's noise falls, edges stay."""

import numpy as np

from p3sim_jax.simulator.fill import median_smoothed


def test_median_smooths_only_psis_depth_and_keeps_edges_and_holes():
  rng = np.random.default_rng(0)
  depth = np.where(np.arange(16)[None, :] < 8, 2.0, 4.0) * np.ones((16, 1))  # a step edge at column 8
  noisy = (depth * (1 + 0.05 * rng.standard_normal((16, 16))))[None].astype(np.float32)
  given = np.zeros((16, 16), bool)
  given[:, :3] = True  # Gamma's exact depth: kept
  noisy[0, :, :3] = depth[:, :3]
  noisy[0, 12:, 12:] = 0.0  # no depth there: stays none
  out = median_smoothed(noisy, given, 5)
  np.testing.assert_array_equal(out[0, :, :3], noisy[0, :, :3])
  assert not out[0, 12:, 12:].any()
  inner = np.zeros((16, 16), bool)
  inner[2:-2, 3:6] = inner[2:10, 11:14] = True  # away from the edge, the holes and the border
  err = lambda x: np.abs(x[0] - depth)[inner].mean()
  assert err(out) < 0.5 * err(noisy)  # the noise falls
  np.testing.assert_allclose(out[0, 4:12, 7], 2.0, rtol=0.1)  # the edge stays where it is
  np.testing.assert_allclose(out[0, 4:12, 8], 4.0, rtol=0.1)
  np.testing.assert_array_equal(median_smoothed(noisy, given, 0), noisy)
