"""Metrics on cases whose answers are known by hand."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax.registration import metrics
from spinnet_jax.datasets.base import random_rotation


def _transform(rotation=np.eye(3), translation=(0.0, 0.0, 0.0)):
  out = np.eye(4)
  out[:3, :3] = rotation
  out[:3, 3] = translation
  return out


def _rot_z(degrees):
  a = np.radians(degrees)
  return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_mutual_nearest_neighbours_by_hand():
  source = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
  target = np.array([[0.1, 0.0], [0.9, 0.1], [0.2, 0.0]])
  # source 0 -> target 0 and back (mutual); source 1 -> target 1 and back (mutual);
  # source 2 -> target 1, but target 1's nearest is source 1: not mutual. Target 2 -> source 0,
  # which prefers target 0: not mutual.
  np.testing.assert_array_equal(metrics.mutual_nearest_neighbours(source, target),
                                [[0, 0], [1, 1]])


def test_mutual_nearest_neighbours_of_a_permutation():
  rng = np.random.default_rng(0)
  desc = rng.normal(size=(500, 32))
  perm = rng.permutation(500)
  matches = metrics.mutual_nearest_neighbours(desc, desc[perm])
  assert len(matches) == 500
  np.testing.assert_array_equal(perm[matches[:, 1]], matches[:, 0])


def test_mutual_nearest_neighbours_rejects_mismatched_dims():
  with pytest.raises(ValueError, match="same D"):
    metrics.mutual_nearest_neighbours(np.zeros((3, 32)), np.zeros((3, 33)))
  assert metrics.mutual_nearest_neighbours(np.zeros((0, 4)), np.zeros((3, 4))).shape == (0, 2)


def test_inlier_ratio_and_fmr_by_hand():
  transform = _transform(translation=(1.0, 0.0, 0.0))
  source = np.array([[0.0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]])
  # Targets at T @ source plus offsets 0.0, 0.05, 0.099 and 0.2 along z.
  target = source + [1.0, 0, 0] + np.array([[0, 0, 0.0], [0, 0, 0.05], [0, 0, 0.099], [0, 0, 0.2]])
  matches = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
  residuals = metrics.match_residuals(source, target, matches, transform)
  np.testing.assert_allclose(residuals, [0.0, 0.05, 0.099, 0.2], atol=1e-12)
  assert metrics.inlier_ratio(residuals) == 0.75
  assert metrics.inlier_ratio(residuals, tau_1=0.06) == 0.5
  assert metrics.inlier_ratio(np.zeros(0)) == 0.0
  assert metrics.feature_matching_recall([0.75, 0.05, 0.04, 0.051]) == 0.5  # strictly above 0.05
  assert metrics.feature_matching_recall([0.75, 0.05], tau_2=0.8) == 0.0


def test_fmr_curves():
  residuals = [np.array([0.01, 0.5]), np.array([0.2, 0.3]), np.array([0.08, 0.09, 1.0, 1.0])]
  np.testing.assert_array_equal(metrics.fmr_curve_over_tau1(residuals, [0.05, 0.1, 0.25, 0.4]),
                                [1 / 3, 2 / 3, 1.0, 1.0])
  # IRs at 0.10 m: 0.5, 0.0, 0.5.
  np.testing.assert_array_equal(metrics.fmr_curve_over_tau2(residuals, [0.0, 0.4, 0.5]),
                                [2 / 3, 2 / 3, 0.0])


def test_quaternion_round_trip():
  for seed in range(50):
    rotation = random_rotation(seed)
    w, x, y, z = metrics.rotation_to_quaternion(rotation)
    assert w >= 0
    rebuilt = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(rebuilt, rotation, atol=1e-12)
  np.testing.assert_allclose(metrics.rotation_to_quaternion(_rot_z(180)), [0, 0, 0, 1], atol=1e-12)


def test_registration_rmse_by_hand():
  ground_truth = _transform(random_rotation(3), (0.3, -0.2, 1.0))
  info = np.diag([100.0, 100.0, 100.0, 40.0, 40.0, 40.0])
  assert (metrics.registration_rmse(ground_truth, ground_truth, info)
          == pytest.approx(0.0, abs=1e-12))
  # A pure translation error of (0.1, 0.2, 0.2) in the source frame: RMSE = |t| = 0.3.
  estimated = ground_truth @ _transform(translation=(0.1, 0.2, 0.2))
  assert metrics.registration_rmse(estimated, ground_truth, info) == pytest.approx(0.3, abs=1e-12)
  # A rotation error of 2a about z: quaternion vector (0, 0, sin a), so RMSE^2 = 40 sin^2 a / 100.
  estimated = ground_truth @ _transform(rotation=_rot_z(20))
  expected = np.sqrt(40 * np.sin(np.radians(10)) ** 2 / 100)
  assert metrics.registration_rmse(estimated, ground_truth, info) == pytest.approx(expected)
  assert metrics.registration_recall([0.0, 0.19, 0.2, 3.0]) == 0.5
  with pytest.raises(ValueError, match="point count"):
    metrics.registration_rmse(estimated, ground_truth, np.zeros((6, 6)))


def test_registration_rmse_matches_point_displacement_on_a_real_information_matrix():
  # gt.info holds sum over the overlap of J^T J for the first-order displacement
  # J x = t + 2 q x p; so for a small error the RMSE equals the RMS displacement of those points.
  rng = np.random.default_rng(1)
  points = rng.uniform(-1, 1, size=(2000, 3))
  info = np.zeros((6, 6))
  for p in points:
    skew = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
    jac = np.concatenate([np.eye(3), -2 * skew], axis=1)
    info += jac.T @ jac
  np.testing.assert_allclose(metrics.information_matrix(points), info, rtol=1e-10, atol=1e-9)
  error = _transform(_rot_z(0.5), (0.003, -0.002, 0.001))
  moved = metrics.transform_points(error, points)
  rms = np.sqrt(np.mean(np.sum((moved - points) ** 2, axis=1)))
  assert metrics.registration_rmse(error, np.eye(4), info) == pytest.approx(rms, rel=1e-3)


def test_rotation_and_translation_errors():
  a = _transform(_rot_z(30), (1.0, 2.0, 3.0))
  b = _transform(_rot_z(35), (1.0, 2.0, 3.5))
  assert metrics.rotation_error_deg(a, b) == pytest.approx(5.0)
  assert metrics.translation_error(a, b) == pytest.approx(0.5)
  # Identical rotations whose cosine rounds just past 1 must give 0, not NaN.
  r = random_rotation(11)
  assert metrics.rotation_error_deg(_transform(r), _transform(r)) == pytest.approx(0.0, abs=1e-5)
  assert metrics.rotation_error_deg(_transform(r), _transform(r * (1 + 1e-15))) < 1e-5
  assert metrics.success_rate([0.1, 1.9, 2.1, 0.5], [1.0, 4.9, 1.0, 5.0]) == 0.5
