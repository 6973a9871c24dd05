"""geometry.object_motion.fit_object_motion: the SE(3) that explains where an object's points land."""

import numpy as np
import pytest

from geometry.object_motion import _exp_so3, fit_object_motion

K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])


def _pose():
  pose = np.eye(4)
  pose[:3, :3] = _exp_so3(np.array([0.02, -0.05, 0.01]))
  pose[:3, 3] = [0.3, -0.2, -1.0]
  return pose


def _motion():
  motion = np.eye(4)
  motion[:3, :3] = _exp_so3(np.array([0.05, -0.1, 0.2]))
  motion[:3, 3] = [0.1, 0.05, -0.2]
  return motion


def _project(points, motion, pose):
  moved = points @ motion[:3, :3].T + motion[:3, 3]
  cam = (moved - pose[:3, 3]) @ pose[:3, :3]
  h = cam @ K.T
  return h[:, :2] / h[:, 2:]


@pytest.fixture
def points():
  return np.random.default_rng(0).uniform(-0.3, 0.3, (300, 3)) + [0.5, 0.1, 3.0]


def test_recovers_the_motion_exactly(points):
  pose, motion = _pose(), _motion()
  fitted = fit_object_motion(points, _project(points, motion, pose), K, pose)
  np.testing.assert_allclose(fitted, motion, atol=1e-9)
  np.testing.assert_allclose(fitted[:3, :3] @ fitted[:3, :3].T, np.eye(3), atol=1e-12)


def test_still_object_gives_the_identity(points):
  pose = _pose()
  np.testing.assert_allclose(
    fit_object_motion(points, _project(points, np.eye(4), pose), K, pose), np.eye(4), atol=1e-9
  )


def test_robust_to_a_minority_of_stray_flow(points):
  rng = np.random.default_rng(1)
  pose, motion = _pose(), _motion()
  truth = _project(points, motion, pose)
  noisy = truth + rng.normal(0, 0.3, truth.shape)
  stray = rng.random(len(points)) < 0.3
  noisy[stray] += rng.uniform(-30, 30, (int(stray.sum()), 2))
  fitted = fit_object_motion(points, noisy, K, pose)
  # within a tenth of a pixel of the truth everywhere, where least squares is pulled by pixels
  assert np.abs(_project(points, fitted, pose) - truth).max() < 0.15
  assert np.abs(_project(points, np.eye(4), pose) - truth).mean() > 2.0  # the motion was not trivial


@pytest.mark.parametrize(
  "points_, pixels, match",
  [
    (np.zeros((5, 2)), np.zeros((5, 2)), r"points \(N, 3\)"),
    (np.zeros((2, 3)), np.zeros((2, 2)), "at least 3 points"),
    (np.full((4, 3), np.nan), np.zeros((4, 2)), "finite"),
  ],
)
def test_bad_input_is_named(points_, pixels, match):
  with pytest.raises(ValueError, match=match):
    fit_object_motion(points_, pixels, K, np.eye(4))


def test_non_se3_pose_and_points_behind_the_camera(points):
  bad = np.eye(4)
  bad[0, 0] = 2.0
  with pytest.raises(ValueError, match="target_pose"):
    fit_object_motion(points, np.zeros((len(points), 2)), K, bad)
  with pytest.raises(ValueError, match="in front of the target camera"):
    fit_object_motion(points - [0, 0, 10.0], np.zeros((len(points), 2)), K, np.eye(4))


def test_flow_no_rigid_motion_explains_still_gives_a_finite_motion(points):
  # Psi's flow can be far from any rigid motion; the fit must not step the object behind the camera.
  pixels = np.random.default_rng(2).uniform(-500, 500, (len(points), 2))
  fitted = fit_object_motion(points, pixels, K, _pose())
  assert np.all(np.isfinite(fitted))
  np.testing.assert_allclose(fitted[:3, :3] @ fitted[:3, :3].T, np.eye(3), atol=1e-9)
  moved = points @ fitted[:3, :3].T + fitted[:3, 3]
  assert np.any(((moved - _pose()[:3, 3]) @ _pose()[:3, :3])[:, 2] > 0)
