"""`describe` as JAX code: under jit and vmap, with weights as arguments, compiled once."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spinnet_jax
from spinnet_jax import api
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import programs
from helpers import random_model, surface_cloud
from test_api import PRESET, cloud, model  # pylint: disable=unused-import (shared fixtures)


def _cosines(a, b) -> np.ndarray:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


@pytest.mark.slow
def test_describe_under_jit_agrees_with_the_eager_call(model, cloud):
  eager = spinnet_jax.describe(cloud, cloud[:6], model=model, seed=3)
  jitted = jax.jit(lambda p, k: spinnet_jax.describe(p, k, model=model, seed=3))(
      jnp.asarray(cloud, jnp.float32), jnp.asarray(cloud[:6], jnp.float32))
  assert isinstance(jitted, jax.Array) and jitted.shape == (6, 32)
  assert _cosines(jitted, eager).min() > 0.9999
  keyed = jax.jit(lambda p, k, key: spinnet_jax.describe(p, k, model=model, key=key))(
      cloud.astype(np.float32), cloud[:6].astype(np.float32), jax.random.key(3))
  np.testing.assert_allclose(np.asarray(keyed), np.asarray(jitted), atol=1e-6)


@pytest.mark.slow
def test_describe_under_vmap_over_clouds(model, cloud):
  points = jnp.asarray(cloud, jnp.float32)
  clouds = jnp.stack([points, points[::-1]])
  batched = jax.vmap(lambda p, k: spinnet_jax.describe(p, k, model=model))(
      clouds, jnp.stack([points[:4], points[4:8]]))
  assert batched.shape == (2, 4, 32)
  eager = spinnet_jax.describe(cloud[::-1], cloud[4:8], model=model)
  # Another scan order (the reversed cloud) draws other patches; the same points stay close.
  assert _cosines(batched[1], eager).min() > 0.99


def test_pure_form_takes_the_weights_as_an_argument(model, cloud):
  fn = spinnet_jax.make_describe_fn(model, batch_size=4)
  points = jnp.asarray(cloud, jnp.float32)
  key = jax.random.key(0)
  applied = jax.jit(fn.apply)(fn.params, points, points[:5], key)
  np.testing.assert_allclose(np.asarray(applied), np.asarray(jax.jit(fn)(points, points[:5], key)),
                             atol=1e-6)
  other = random_model(PRESET, seed=7)
  assert np.abs(np.asarray(jax.jit(fn.apply)(other.params, points, points[:5], key))
                - np.asarray(applied)).max() > 1e-3, "the weights come from the argument"


@pytest.mark.parametrize("keypoints,key,error,message", [
    (np.zeros((4, 2), np.float32), None, ValueError, r"keypoints must have shape \(K, 3\)"),
    (np.zeros((4, 3), np.float32), np.zeros(3, np.float32), TypeError, "PRNG key"),
])
def test_shape_errors_come_at_trace_time(model, cloud, keypoints, key, error, message):
  with pytest.raises(error, match=message):
    jax.jit(lambda p, k: spinnet_jax.describe(p, k, model=model, key=key)).lower(
        cloud.astype(np.float32), keypoints)
  fn = spinnet_jax.make_describe_fn(model)
  with pytest.raises(error, match=message):
    jax.jit(fn).lower(cloud.astype(np.float32), keypoints,
                      jax.random.key(0) if key is None else key)


def test_clouds_of_similar_sizes_and_reloaded_models_compile_once(cloud):
  preset = PRESET.replace(name="compile_count")  # programs of its own, counted from zero
  search = api.neighbour_search(preset)
  first = random_model(preset, seed=1)
  network = programs.network_program(first.graphdef, preset)
  rng = np.random.default_rng(5)
  for size, seed in ((20_000, 1), (21_000, 2), (23_000, 1)):
    points = surface_cloud(rng, size, 0.5)
    # A second model of the same structure (a model loaded twice) shares the program.
    spinnet_jax.describe(points, points[:8], model=random_model(preset, seed=seed),
                         batch_size=8)
  assert search.traces == 1 and network.traces == 1, (search.traces, network.traces)
  # 11 patches at batch_size=8: the partial last batch is padded onto the same program.
  spinnet_jax.describe(points, points[:11], model=first, batch_size=8)
  assert network.traces == 1


def test_small_calls_run_at_a_small_bucket(model, cloud, monkeypatch):
  assert [api.network_batch(k, 300) for k in (1, 3, 24, 200, 300, 1000)] == [
      1, 4, 32, 256, 300, 300]
  assert api.network_batch(3, 8, num_devices=2) == 4 and api.network_batch(9, 8, 2) == 8
  shapes = []
  original = model_lib.SpinNetModel.describe_offsets
  monkeypatch.setattr(model_lib.SpinNetModel, "describe_offsets",
                      lambda self, o, k, **kw: shapes.append(o.shape) or original(self, o, k,
                                                                                   **kw))
  spinnet_jax.describe(cloud, cloud[:24], model=model, batch_size=300)
  assert shapes == [(32, 256, 3)]


@pytest.mark.slow
def test_vmap_over_padded_clouds_of_different_sizes_equals_each_cloud_alone(model, cloud):
  fn = spinnet_jax.make_describe_fn(model, batch_size=4)
  key = jax.random.key(11)
  sizes = (1500, 2600)  # one round below 1626 rows, two above: both kinds of scan order
  rng = np.random.default_rng(3)
  clouds = [cloud[rng.choice(len(cloud), n, replace=False)].astype(np.float32) for n in sizes]
  keypoints = np.stack([c[:5] for c in clouds])
  sensors = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.05]], np.float32)
  rows = 3000
  # Padding rows on the surface itself: a patch that used one would differ.
  padded = np.stack([np.concatenate([c, np.repeat(c[:1], rows - len(c), 0)]) for c in clouds])
  batched = jax.jit(jax.vmap(lambda p, k, s, n: fn(p, k, key, sensor=s, num_valid=n)))(
      padded, keypoints, sensors, np.asarray(sizes, np.int32))
  for i, c in enumerate(clouds):
    alone = jax.jit(lambda p, k, s: fn(p, k, key, sensor=s))(c, keypoints[i], sensors[i])
    np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(alone), atol=2e-5)
    eager = spinnet_jax.describe(c, keypoints[i], model=model, key=key, sensor=sensors[i])
    assert _cosines(batched[i], eager).min() > 0.9999
  # Without num_valid the padding rows would be part of the cloud: other patches.
  unmasked = jax.jit(lambda p, k: fn(p, k, key))(padded[0], keypoints[0])
  assert np.abs(np.asarray(unmasked) - np.asarray(batched[0])).max() > 1e-4
