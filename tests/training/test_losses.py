"""The contrastive loss against hand-computed values of the published definition."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spinnet_jax.training import losses


def test_loss_on_a_hand_made_distance_matrix():
  distances = jnp.array([[0.05, 1.00, 2.00],    # d_pos 0.05 -> 0;   d_neg 1.00 -> 0.4
                         [0.30, 0.50, 1.60],    # d_pos 0.50 -> 0.4; d_neg 0.30 -> 1.1 (wrong)
                         [1.50, 1.45, 0.20]])   # d_pos 0.20 -> 0.1; d_neg 1.45 -> 0
  loss, metrics = losses.hardest_contrastive_from_distances(distances)
  np.testing.assert_allclose(loss, (0.4 + 0.4 + 1.1 + 0.1) / 3, rtol=1e-6)
  np.testing.assert_allclose(metrics["accuracy"], 2 / 3, rtol=1e-6)
  np.testing.assert_allclose(metrics["positive_distance"], (0.05 + 0.5 + 0.2) / 3, rtol=1e-6)
  np.testing.assert_allclose(metrics["negative_distance"], (1.0 + 0.3 + 1.45) / 3, rtol=1e-6)


def test_margins_are_respected_and_configurable():
  distances = jnp.array([[0.0, 2.0], [2.0, 0.0]])
  loss, metrics = losses.hardest_contrastive_from_distances(distances)
  assert float(loss) == 0.0 and float(metrics["accuracy"]) == 1.0
  loss, _ = losses.hardest_contrastive_from_distances(distances, positive_margin=-0.5,
                                                      negative_margin=2.5)
  np.testing.assert_allclose(loss, 0.5 + 0.5, rtol=1e-6)


def test_loss_from_descriptors_normalises_and_matches_numpy(keys):
  anchors = jax.random.normal(keys(), (6, 32)) * 3.0
  positives = anchors + 0.3 * jax.random.normal(keys(), (6, 32))
  loss, metrics = losses.hardest_contrastive_loss(anchors, positives)
  a = np.asarray(anchors, np.float64)
  p = np.asarray(positives, np.float64)
  a /= np.linalg.norm(a, axis=1, keepdims=True)
  p /= np.linalg.norm(p, axis=1, keepdims=True)
  d = np.sqrt(((a[:, None] - p[None]) ** 2).sum(-1) + 1e-12)
  d_pos = np.diag(d)
  d_neg = np.where(np.eye(6, dtype=bool), np.inf, d).min(axis=1)
  expected = np.mean(np.maximum(d_pos - 0.1, 0) + np.maximum(1.4 - d_neg, 0))
  np.testing.assert_allclose(loss, expected, rtol=1e-5)
  np.testing.assert_allclose(metrics["accuracy"], np.mean(d_pos < d_neg))


def test_gradient_is_finite_for_identical_descriptors(keys):
  anchors = jax.random.normal(keys(), (4, 32))
  grad = jax.grad(lambda a: losses.hardest_contrastive_loss(a, anchors)[0])(anchors)
  assert np.all(np.isfinite(np.asarray(grad)))


def test_batch_of_one_is_refused():
  with pytest.raises(ValueError, match="at least 2 pairs"):
    losses.hardest_contrastive_from_distances(jnp.zeros((1, 1)))
