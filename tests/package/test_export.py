"""`spinnet_jax.export`: the describe program as a serialised jax.export artifact."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spinnet_jax
from helpers import random_model, surface_cloud
from test_api import PRESET, model  # pylint: disable=unused-import (shared fixtures)


@pytest.fixture(scope="module")
def cloud():
  return surface_cloud(np.random.default_rng(2), 1500, 0.5).astype(np.float32)


def _cosines(a, b) -> np.ndarray:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


def test_round_trip_on_cpu_equals_describe(model, cloud):
  keypoints = cloud[::300][:5]
  exported = spinnet_jax.export(model, num_points=cloud.shape[0], num_keypoints=5,
                                platforms=("cpu",))
  blob = exported.serialize()
  assert isinstance(blob, (bytes, bytearray)) and len(blob) > 0
  restored = jax.export.deserialize(blob)
  key = jax.random.key(7)
  out = np.asarray(restored.call(jnp.asarray(cloud), jnp.asarray(keypoints), key))
  expected = spinnet_jax.describe(cloud, keypoints, model=model, key=key)
  assert out.shape == (5, 32)
  assert _cosines(out, expected).min() > 0.9999


def test_weights_as_argument_takes_any_weights_of_the_network(model, cloud):
  keypoints = cloud[:3]
  exported = spinnet_jax.export(model, num_points=cloud.shape[0], num_keypoints=3,
                                platforms=("cpu",), weights_as_argument=True)
  restored = jax.export.deserialize(exported.serialize())
  key = jax.random.key(1)
  other = random_model(PRESET, seed=4)
  for weights_of in (model, other):
    out = restored.call(spinnet_jax.export_weights(weights_of), jnp.asarray(cloud),
                        jnp.asarray(keypoints), key)
    expected = spinnet_jax.describe(cloud, keypoints, model=weights_of, key=key)
    assert _cosines(out, expected).min() > 0.9999


def test_lowering_for_cuda_succeeds_without_a_gpu(model):
  exported = spinnet_jax.export(model, num_points=512, num_keypoints=2, platforms=("cpu", "cuda"))
  assert exported.platforms == ("cpu", "cuda")
  text = exported.mlir_module()
  assert "func.func public @main" in text
  assert len(exported.serialize()) > 0


def test_bad_shapes_are_refused(model):
  with pytest.raises(spinnet_jax.SpinNetInputError, match="num_points"):
    spinnet_jax.export(model, num_points=0, num_keypoints=2)
