"""Gradients of descriptors with respect to the points and the weights, against finite differences
(the method and its limits: tests/gradient_check.py; 20 directions: benchmarks/gradient_check.py)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from gradient_check import STEPS, PointGradientCheck

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def check(weights_home, golden):
  del weights_home
  return PointGradientCheck(golden("3dmatch")["patches"][0])  # a real 3DMatch patch


def test_gradient_with_respect_to_the_points_matches_finite_differences(check):
  assert np.isfinite(check.grad).all() and np.abs(check.grad).max() > 0
  # Smooth, resolvable segments are rare (seed 0: 2 in 150 tries; 71 crossed a boundary, 17 a
  # kink, 60 were below the noise floor); benchmarks/gradient_check.py collects 20.
  found = check.search(wanted=2, max_tries=150)
  assert len(found.errors) == 2, found
  assert max(found.errors) < 1e-2, found


def test_gradient_with_respect_to_the_weights_matches_finite_differences(check):
  params, cloud = check.params, check.cloud
  grad = jax.jit(jax.grad(check.scalar))(params, cloud)
  leaves = jax.tree.leaves(grad)
  assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
  assert any(np.abs(np.asarray(g)).max() > 0 for g in leaves)
  rng = np.random.default_rng(1)
  eps = 1e-3
  shift = jax.jit(lambda p, d, t: jax.tree.map(lambda a, b: a + t * b, p, d))
  values = jax.jit(check.scalar)
  for _ in range(3):
    direction = jax.tree.map(lambda a: rng.normal(size=a.shape).astype(np.float32), params)
    norm = np.sqrt(sum(float(np.sum(np.square(d))) for d in jax.tree.leaves(direction)))
    direction = jax.tree.map(lambda d: d / norm, direction)
    analytic = sum(float(np.sum(np.asarray(g) * d)) for g, d in
                   zip(jax.tree.leaves(grad), jax.tree.leaves(direction)))
    samples = [values(shift(params, direction, eps * t), cloud) for t in STEPS]
    numeric = float(np.polyfit(eps * STEPS, np.asarray(samples, np.float64), 1)[0])
    assert abs(numeric - analytic) < 1e-2 * max(abs(analytic), 1.0), (numeric, analytic)
