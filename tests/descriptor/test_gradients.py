"""Gradients of descriptors with respect to the points and the weights, against finite differences
(the method and its limits: tests/gradient_check.py), with the released 3DMatch weights on the
coarse grid (gradient_check.COARSE; the model's own grid and more directions:
benchmarks/descriptor/gradient_check.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gradient_check import COARSE, STEPS, PointGradientCheck
from spinnet_jax.descriptor import spatial_transformer

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def check(weights_home, golden):
  del weights_home
  return PointGradientCheck(golden("3dmatch")["patches"][0], geometry=COARSE)  # a real patch


@pytest.fixture(scope="module")
def full_grid(weights_home, golden):
  """The same patch on the model's own grid, with the weights' gradient. The weights keep the
  full grid: on the coarse one the finite differences over the weights do not settle (relative
  error 0.5-23 % at steps of 1e-3, 0.2-2 % at 3e-5, where float32 noise takes over; 0.2-1.4 % at
  3e-4 on a grid of 20 x 40 voxels of 16 points; measured over five directions), while on the
  full grid they agree within 1e-2."""
  del weights_home
  return PointGradientCheck(golden("3dmatch")["patches"][0], weight_grad=True)


def test_gradient_of_the_3dmatch_model_matches_finite_differences(check):
  # The same through the reference axis. Turning it, a moved point carries every other point
  # by ~1e-4 of its own step, and float32's eigh leaves ~1e-5 of noise in the scalar, so only
  # strong directions resolve (benchmarks/descriptor/gradient_check.py: 20 on the full grid).
  # On the coarse grid derivatives are smaller: min change 1e-4 over 11 samples, segments up to
  # 2e-4 m. Directions move the 16 points of largest gradient. Measured: 5 of 121 drawn (97 below
  # the noise floor, 17 kinks), max error 0.0038, 4 different points.
  assert np.isfinite(check.grad).all() and np.abs(check.grad).max() > 0
  found = check.search(wanted=5, max_tries=2000, max_eps=2e-4, min_change=1e-4, num_samples=11,
                       candidates=16)
  assert len(found.segments) == 5, found
  assert found.errors.max() < 1e-2, found
  assert len({s.point for s in found.segments}) >= 3, found  # not one point's directions


def test_forward_and_reverse_mode_agree_on_the_points(check):
  rng = np.random.default_rng(3)
  direction = rng.normal(size=check.cloud.shape).astype(np.float32)
  # Not the point at the keypoint: its max-pool tie is a kink at the input (gradient_check.py).
  direction[(check.cloud == check.keypoint).all(axis=1)] = 0
  direction /= np.linalg.norm(direction)
  # The search's forward-mode program (the descriptor's derivative), projected as the scalar is.
  _, derivative = check.forwards(check.cloud[None], direction[None])
  forward = float(derivative[0].astype(np.float64) @ check.scalar_weights)
  reverse = float(np.sum(check.grad.astype(np.float64) * direction))
  scale = float(np.sum(np.abs(check.grad * direction)))
  assert abs(float(forward) - reverse) < 1e-4 * scale, (forward, reverse, scale)


def test_gradient_with_respect_to_the_weights_matches_finite_differences(full_grid):
  check = full_grid
  params, cloud = check.params, check.cloud
  grad = check.weight_grad  # jax.grad of the scalar w.r.t. the weights (with the points' own)
  leaves = jax.tree.leaves(grad)
  assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
  assert any(np.abs(np.asarray(g)).max() > 0 for g in leaves)
  rng = np.random.default_rng(1)
  # Measured over the first five directions of this seed: relative error 0.0008-0.0093 at steps
  # of 1e-3 (the first is 0.0093, near the bound; why larger steps err more was not measured),
  # 0.0024-0.0053 at 3e-4.
  eps = 3e-4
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


def test_gradient_through_the_reference_axis_matches_finite_differences(golden):
  # The reference axis (eigh of the scatter matrix) and the rotation it gives are smooth in the
  # points, and are what a one-point direction barely moves (the tests above). Here 20 random
  # directions moving every point of a real patch, against jax.grad of a fixed projection of
  # the alignment rotation.
  patch = golden("3dmatch")["patches"][0]
  keypoint = jnp.asarray(patch[-1])
  offsets = (patch - patch[-1]).astype(np.float32)
  rng = np.random.default_rng(5)
  weights = jnp.asarray(rng.normal(size=(3, 3)).astype(np.float32))

  def scalar(o):
    axis = spatial_transformer.reference_axis(o, keypoint)
    return jnp.sum(weights * spatial_transformer.alignment_rotation(axis))

  grad = np.asarray(jax.jit(jax.grad(scalar))(jnp.asarray(offsets)), np.float64)
  values = jax.jit(jax.vmap(scalar))
  eps, errors = 1e-1, []  # 2e-3 m per point: the axis is smooth, float32 noise is not
  for _ in range(20):
    direction = rng.normal(size=offsets.shape)
    direction[-1] = 0  # the keypoint's own row stays 0, as in every patch
    direction /= np.linalg.norm(direction)
    samples = (offsets[None] + (eps * STEPS)[:, None, None] * direction[None]).astype(np.float32)
    numeric = float(np.polyfit(eps * STEPS, np.asarray(values(samples), np.float64), 1)[0])
    analytic = float(np.sum(grad * direction))
    errors.append(abs(numeric - analytic) / abs(analytic))
  assert max(errors) < 1e-2, errors
