"""The gradient of the released KITTI model's descriptor with respect to the points, against finite
differences (tests/gradient_check.py; the 3DMatch model and the weights: test_gradients.py, a file
of its own so the two slowest gradient checks can run on different test workers)."""

from __future__ import annotations

import numpy as np
import pytest

from gradient_check import PointGradientCheck

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def kitti_check(weights_home, golden):
  del weights_home
  return PointGradientCheck(golden("kitti")["patches"][0], "kitti")  # a real KITTI scan's patch


def test_gradient_with_respect_to_the_points_matches_finite_differences(kitti_check):
  # The released KITTI model (no reference axis): 20 random one-point directions away from
  # every boundary and kink (tests/gradient_check.py), finite differences against jax.grad.
  check = kitti_check
  assert np.isfinite(check.grad).all() and np.abs(check.grad).max() > 0
  found = check.search(wanted=20, max_tries=2000, max_eps=1e-4, min_change=5e-5,
                       max_kink=5e-3, num_samples=7)
  assert len(found.segments) == 20, found
  assert found.errors.max() < 1e-2, found
  assert len({s.point for s in found.segments}) >= 5, found  # not one point's directions
  for s in found.segments:  # forward and reverse mode agree at every centre
    assert abs(s.forward - s.reverse) < 1e-4 * abs(s.reverse), s
