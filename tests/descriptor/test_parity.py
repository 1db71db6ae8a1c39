"""Parity with the published model: goldens computed by the official code with the released weights.

golden/README.md explains the tolerances: from the stored aligned points every stage is
reproducible to float32 noise; from the raw patches a different (but faithful) float32
eigen-solver moves a few patches across voxel-ball boundaries.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import spinnet_jax
from spinnet_jax.descriptor import spatial_transformer as st
from spinnet_jax.descriptor import voxel_query
from spinnet_jax.descriptor.presets import get_preset

SETTINGS = [("3dmatch", "3dmatch"), ("eth", "eth"), ("kitti", "kitti")]


@pytest.fixture(scope="module")
def models(weights_home):
  return {name: spinnet_jax.load_pretrained(preset) for name, preset in SETTINGS}


def _stages(model, aligned: np.ndarray):
  """Every stage of the network from aligned points, for the first two golden patches."""
  preset = model.preset
  graphdef, state = nnx.split(model.network)

  @jax.jit
  def run(state, aligned):
    net = nnx.merge(graphdef, state)
    volume = jax.vmap(lambda a: st.spun_voxels(a, preset).reshape(preset.volume_shape))(aligned)
    features = net.point_features(volume)
    radial = net.radial_features(features)
    feature_map = net.feature_map(radial)
    return volume, features, radial, feature_map

  return [np.asarray(x) for x in run(state, jnp.asarray(aligned))]


def _descriptors_from_aligned(model, aligned: np.ndarray) -> np.ndarray:
  preset = model.preset
  graphdef, state = nnx.split(model.network)
  run = jax.jit(lambda s, a: nnx.merge(graphdef, s)(
      jax.lax.map(lambda x: st.spun_voxels(x, preset).reshape(preset.volume_shape), a)))
  return np.concatenate([np.asarray(run(state, jnp.asarray(aligned[i:i + 16])))
                         for i in range(0, aligned.shape[0], 16)])


@pytest.mark.parametrize("name,preset", SETTINGS)
def test_voxel_centres_are_bit_exact(golden, name, preset):
  np.testing.assert_array_equal(voxel_query.voxel_centres(get_preset(preset)),
                                golden(name)["voxel_centers"])


@pytest.mark.parametrize("name,preset", SETTINGS)
def test_voxel_query_reproduces_every_hit_count_and_index(golden, name, preset):
  g = golden(name)
  query = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query(a, get_preset(preset))))
  indices, counts = query(jnp.asarray(g["aligned_points"]))
  # Uncapped hit counts of all 48 patches: ball membership is reproduced exactly.
  np.testing.assert_array_equal(np.asarray(counts), g["voxel_hit_count"].astype(np.int32))
  # The golden pads unused slots with the first hit; ours leaves 0. Compare the used slots.
  used = np.arange(30)[None, None, :] < np.asarray(counts)[:2, :, None]
  np.testing.assert_array_equal(np.where(used, np.asarray(indices)[:2], 0),
                                np.where(used, g["ball_idx"], 0))


@pytest.mark.parametrize("name,preset", SETTINGS)
def test_stages_match_from_aligned_points(golden, models, name, preset):
  g = golden(name)
  volume, features, radial, feature_map = _stages(models[name], g["aligned_points"][:2])
  v = get_preset(preset).num_voxels
  np.testing.assert_allclose(volume.reshape(2, v, 30, 3), g["cylinder"], rtol=0, atol=1e-6)
  np.testing.assert_allclose(features, g["voxel_features"].transpose(0, 2, 3, 4, 1), rtol=0,
                             atol=5e-5)
  np.testing.assert_allclose(radial, g["conv3d_out"].transpose(0, 2, 3, 1), rtol=0, atol=5e-5)
  np.testing.assert_allclose(feature_map, g["pre_pool"].transpose(0, 2, 3, 1), rtol=0, atol=5e-5)


@pytest.mark.parametrize("name,preset", SETTINGS)
def test_descriptors_match_from_aligned_points(golden, models, name, preset):
  g = golden(name)
  ours = _descriptors_from_aligned(models[name], g["aligned_points"])
  worst = np.abs(ours - g["descriptor"]).max(axis=1)
  assert worst.max() < 1e-4, f"patches over 1e-4: {np.flatnonzero(worst >= 1e-4)}"


@pytest.mark.parametrize("name", ["3dmatch", "eth"])
def test_reference_axis_matches_in_sign_and_direction(golden, name):
  g = golden(name)
  offsets = g["patches"] - g["keypoints"][:, None, :]
  axes = np.asarray(jax.jit(jax.vmap(st.reference_axis))(offsets, g["keypoints"]))
  assert (np.sum(axes * g["z_axis"], axis=1) > 0).all(), "axis sign differs"
  np.testing.assert_allclose(axes, g["z_axis"], rtol=0, atol=1e-5)
  assert (np.sum(axes * g["keypoints"], axis=1) <= 0).all(), "axis must face the sensor"


@pytest.mark.parametrize("name,preset,min_within", [("3dmatch", "3dmatch", 36),
                                                    ("eth", "eth", 36), ("kitti", "kitti", 48)])
def test_descriptors_match_from_raw_patches(golden, models, name, preset, min_within):
  g = golden(name)
  ours = spinnet_jax.describe_patches(g["patches"], model=models[name], normalize=False,
                                      batch_size=16)
  ref = g["descriptor"]
  cosine = np.sum(ours * ref, 1) / np.linalg.norm(ours, axis=1) / np.linalg.norm(ref, axis=1)
  worst = np.abs(ours - ref).max(axis=1)
  assert cosine.min() > 0.9999, f"min cosine {cosine.min()}"
  assert (worst < 1e-4).sum() >= min_within, f"only {(worst < 1e-4).sum()} of 48 within 1e-4"


@pytest.mark.slow
def test_rotated_golden_patches_keep_published_invariance(golden, models):
  """Random SO(3) rotations about the sensor: the published model reaches mean cosine 0.9986."""
  g = golden("3dmatch")
  plain = spinnet_jax.describe_patches(g["patches"], model=models["3dmatch"], batch_size=16)
  rotated = spinnet_jax.describe_patches(g["patches_rotated"], model=models["3dmatch"],
                                         batch_size=16)
  cosine = np.sum(plain * rotated, axis=1)
  assert cosine.mean() >= 0.998, f"mean cosine {cosine.mean()}"
  reference = spinnet_jax.describe_patches(g["patches_rotated"], model=models["3dmatch"],
                                           normalize=False, batch_size=16)
  np.testing.assert_allclose(
      np.sum(reference * g["descriptor_rotated"], 1) / np.linalg.norm(reference, axis=1) /
      np.linalg.norm(g["descriptor_rotated"], axis=1), 1.0, atol=1e-4)
