"""The gradient of the released KITTI weights' descriptor with respect to the points, against finite
differences (tests/gradient_check.py; the 3DMatch model and the weights: test_gradients.py, a file
of its own so the two gradient checks can run on different test workers). On the coarse grid
(gradient_check.COARSE); the model's own grid: benchmarks/descriptor/gradient_check.py."""

from __future__ import annotations

import numpy as np
import pytest

from gradient_check import COARSE, PointGradientCheck

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def kitti_check(weights_home, golden):
  del weights_home
  # A real KITTI scan's patch; the released weights on the coarse grid (tests/gradient_check.py).
  return PointGradientCheck(golden("kitti")["patches"][0], "kitti", geometry=COARSE)


def test_gradient_with_respect_to_the_points_matches_finite_differences(kitti_check):
  # The released KITTI weights (no reference axis): 20 random one-point directions away from
  # every boundary and kink (tests/gradient_check.py), finite differences against jax.grad.
  # On the coarse grid a point's derivative is smaller (fewer voxels read it), so segments are
  # longer than on the full grid's 1e-4 m; 11 samples each. Measured: 20 of 157 drawn (97 below
  # the noise floor, 32 kinks), max error 0.0019, 12 different points, 44 s at load average 5.
  check = kitti_check
  assert np.isfinite(check.grad).all() and np.abs(check.grad).max() > 0
  found = check.search(wanted=20, max_tries=2000, max_eps=4e-4, min_change=5e-5,
                       max_kink=5e-3, num_samples=11)
  assert len(found.segments) == 20, found
  assert found.errors.max() < 1e-2, found
  assert len({s.point for s in found.segments}) >= 5, found  # not one point's directions
  for s in found.segments:  # forward and reverse mode agree at every centre
    assert abs(s.forward - s.reverse) < 1e-4 * abs(s.reverse), s
