"""Property tests: SO(2) equivariance of the transformer and the cylindrical convolutions.

Rotating an aligned patch about +Z by 2 pi m / L must roll the cylindrical volume by m sectors
and leave the descriptor unchanged; the convolutions must commute with azimuth rolls and must not
wrap the elevation axis. These hold for any weights, so random networks are used.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized
from flax import nnx

from helpers import (assert_azimuth_equivariant, quarter_turns_z, random_model, rotation_z,
                     small_preset, surface_cloud)
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import spatial_transformer as st


def _aligned_patch(preset, seed=0):
  """A real-looking aligned patch: surface points around the keypoint, keypoint last."""
  rng = np.random.default_rng(seed)
  points = surface_cloud(rng, preset.points_per_patch - 1, 0.9 * preset.support_radius,
                         centre=(0.0, 0.0, 0.0))
  return np.concatenate([points, np.zeros((1, 3))]).astype(np.float32)


class VolumeEquivarianceTest(chex.TestCase, parameterized.TestCase):
  """The volume rolls with the patch: exact quarter turns and arbitrary sector multiples."""

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.parameters((80, 20), (80, 40), (80, 60), (60, 15), (60, 45))
  def test_quarter_turn_rolls_volume_exactly(self, sectors, m):
    preset = small_preset("3dmatch" if sectors == 80 else "kitti", azimuth_sectors=sectors)
    volume_fn = self.variant(lambda a: st.spun_voxels(a, preset).reshape(preset.volume_shape))
    patch = _aligned_patch(preset)
    assert_azimuth_equivariant(volume_fn, patch, sectors, m,
                               lambda p: quarter_turns_z(p, 4 * m // sectors), atol=2e-6,
                               min_equal_fraction=0.999)

  @parameterized.parameters((80, 1), (80, 7), (80, 33), (60, 7), (60, 22))
  def test_sector_rotation_rolls_volume(self, sectors, m):
    preset = small_preset("3dmatch" if sectors == 80 else "kitti", azimuth_sectors=sectors)
    volume_fn = jax.jit(lambda a: st.spun_voxels(a, preset).reshape(preset.volume_shape))
    rot = rotation_z(2 * np.pi * m / sectors)
    patch = _aligned_patch(preset, seed=m)
    # float32 rounding of a general rotation can move a point across a ball boundary.
    assert_azimuth_equivariant(volume_fn, patch, sectors, m, lambda p: p @ rot.T, atol=2e-6,
                               min_equal_fraction=0.995)


def _feature_maps(model, patch):
  """The network's (K, L, 32) map before the global max, for one aligned patch."""
  preset, net = model.preset, model.network
  volume = st.spun_voxels(jnp.asarray(patch), preset).reshape((1,) + preset.volume_shape)
  return np.asarray(net.feature_map(net.radial_features(net.point_features(volume))))[0]


@pytest.mark.parametrize("sectors,m", [(80, 20), (80, 7), (60, 15), (60, 7)])
def test_descriptor_is_invariant_to_sector_rotations(sectors, m):
  preset = small_preset("kitti" if sectors == 60 else "3dmatch", azimuth_sectors=sectors,
                        use_reference_axis=False)
  model = random_model(preset, seed=sectors + m)
  patch = _aligned_patch(preset, seed=3)
  exact = m % (sectors // 4) == 0
  if exact:
    turned = quarter_turns_z(patch, 4 * m // sectors)
  else:
    turned = (patch.astype(np.float64) @ rotation_z(2 * np.pi * m / sectors).T).astype(np.float32)
  base_map, turned_map = _feature_maps(model, patch), _feature_maps(model, turned)
  # Scale of a real change: the maps of another patch. Tolerances are relative to it, so the
  # test is as strict for random weights (small activations) as for trained ones.
  other = _feature_maps(model, _aligned_patch(preset, seed=4))
  scale = np.abs(other - base_map).max()
  assert scale > 0
  # The whole convolution stack is equivariant: its map rolls by m sectors ...
  error = np.abs(turned_map - np.roll(base_map, m, axis=1)).max(axis=-1)
  if exact:
    assert error.max() <= 1e-2 * scale, (error.max(), scale)
  else:  # rounding moves a few points across voxel boundaries
    assert (error > 0.1 * scale).mean() <= 0.05, (error > 0.1 * scale).mean()
  # ... and unrolled it would not match: the check can fail.
  assert np.abs(turned_map - base_map).max() > 0.1 * scale
  # The global max, the descriptor, does not change.
  base, rotated = base_map.max(axis=(0, 1)), turned_map.max(axis=(0, 1))
  assert np.abs(rotated - base).max() <= (1e-2 if exact else 0.1) * scale


@pytest.mark.parametrize("precision", network_lib.PRECISIONS)
@pytest.mark.parametrize("m", [1, 5, 37])
def test_conv3d_commutes_with_azimuth_rolls(keys, m, precision):
  conv = network_lib.CylindricalConv3d(4, 6, rngs=nnx.Rngs(m))
  x = jax.random.normal(keys(), (2, 9, 10, 40, 4))
  chex.assert_trees_all_close(conv(jnp.roll(x, m, axis=3), precision=precision),
                              jnp.roll(conv(x, precision=precision), m, axis=3), atol=1e-5)
  chex.assert_shape(conv(x), (2, 7, 10, 40, 6))


@pytest.mark.parametrize("precision", network_lib.PRECISIONS)
@pytest.mark.parametrize("kernel,dilation,m", [(3, 1, 3), (3, 4, 11), (2, 16, 5), (2, 8, 79)])
def test_conv2d_commutes_with_azimuth_rolls(keys, kernel, dilation, m, precision):
  conv = network_lib.CylindricalConv2d(5, 3, kernel, dilation, rngs=nnx.Rngs(0))
  x = jax.random.normal(keys(), (2, 40, 80, 5))
  chex.assert_trees_all_close(conv(jnp.roll(x, m, axis=2), precision=precision),
                              jnp.roll(conv(x, precision=precision), m, axis=2), atol=1e-5)
  chex.assert_shape(conv(x), (2, 40, 80, 3))


def test_convolutions_wrap_azimuth_but_not_elevation():
  conv = network_lib.CylindricalConv2d(1, 1, 3, 1, rngs=nnx.Rngs(0))
  conv.kernel[...] = jnp.ones((3, 3, 1, 1))
  conv.bias[...] = jnp.zeros((1,))
  impulse = jnp.zeros((1, 6, 8, 1)).at[0, 0, 0, 0].set(1.0)
  out = np.asarray(conv(impulse))[0, :, :, 0]
  assert out[0, 7] == 1.0 and out[1, 7] == 1.0, "azimuth must wrap around"
  assert out[5, 0] == 0.0 and out[5, 7] == 0.0 and out[5, 1] == 0.0, "elevation must not wrap"
  conv3 = network_lib.CylindricalConv3d(1, 1, rngs=nnx.Rngs(0))
  conv3.kernel[...] = jnp.ones((3, 3, 3, 1, 1))
  conv3.bias[...] = jnp.zeros((1,))
  impulse3 = jnp.zeros((1, 3, 6, 8, 1)).at[0, 1, 0, 0, 0].set(1.0)
  out3 = np.asarray(conv3(impulse3))[0, 0, :, :, 0]
  assert out3[0, 7] == 1.0 and out3[5, 0] == 0.0 and out3[5, 7] == 0.0


def test_conv3d_equals_native_3d_convolution(keys):
  """The radial-stacking trick computes exactly the published Conv3d with cylindrical padding."""
  conv = network_lib.CylindricalConv3d(3, 4, rngs=nnx.Rngs(1))
  x = jax.random.normal(keys(), (2, 9, 6, 12, 3))
  padded = jnp.pad(jnp.pad(x, ((0, 0), (0, 0), (0, 0), (1, 1), (0, 0)), mode="wrap"),
                   ((0, 0), (0, 0), (1, 1), (0, 0), (0, 0)))
  native = jax.lax.conv_general_dilated(padded, conv.kernel[...], (1, 1, 1), "VALID",
                                        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                        precision=jax.lax.Precision.HIGHEST) + conv.bias[...]
  chex.assert_trees_all_close(conv(x), native, atol=1e-5)
