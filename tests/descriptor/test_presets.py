"""The published presets hold the published geometry, and impossible geometries are refused."""

from __future__ import annotations

import dataclasses

import pytest

from spinnet_jax.descriptor import presets


@pytest.mark.parametrize("name,radius,voxel_radius,rings,sectors,axis,weights", [
    ("3dmatch", 0.30, 0.04, 40, 80, True, "3DMatch"),
    ("eth", 0.80, 0.10, 40, 80, True, "3DMatch"),
    ("kitti", 2.0, 0.30, 30, 60, False, "KITTI"),
    ("kitti_to_3dmatch", 0.45, 0.15, 30, 60, True, "KITTI"),
    ("3dmatch_to_kitti", 3.0, 0.50, 40, 80, False, "3DMatch"),
])
def test_published_presets(name, radius, voxel_radius, rings, sectors, axis, weights):
  preset = presets.get_preset(name)
  assert (preset.support_radius, preset.voxel_radius) == (radius, voxel_radius)
  assert (preset.radial_shells, preset.elevation_rings, preset.azimuth_sectors) == (9, rings,
                                                                                     sectors)
  assert (preset.points_per_voxel, preset.points_per_patch) == (30, 2048)
  assert preset.use_reference_axis is axis and preset.weights == weights
  with pytest.raises(dataclasses.FrozenInstanceError):
    preset.support_radius = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("changes,message", [
    (dict(elevation_rings=8), "elevation_rings must be at least 9"),
    (dict(radial_shells=7), "radial_shells must be 9"),
    (dict(azimuth_sectors=0), "azimuth_sectors must be a positive integer"),
    (dict(voxel_radius=0.0), "voxel_radius must be > 0"),
    (dict(patch_sampling="nearest"), "patch_sampling must be"),
    (dict(empty_voxel="drop"), "empty_voxel must be"),
])
def test_impossible_geometries_are_refused(changes, message):
  with pytest.raises(ValueError, match=message):
    presets.get_preset("3dmatch").replace(**changes)


def test_unknown_name_lists_the_presets():
  with pytest.raises(ValueError, match="3dmatch_to_kitti"):
    presets.get_preset("3dmatch_large")
