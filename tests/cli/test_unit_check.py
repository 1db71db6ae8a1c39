"""The unit check on real data (issue 34, 4): it reads the point spacing, says what it measured
and what to pass, gives one answer for every crop of a cloud, and never tells a user who converted
a cloud that it looks like another unit.

Before, it read the bounding box: one crop of an airborne tile in feet "looked like millimetres",
another "like centimetres", and after --scale 0.3048 it still "looked like centimetres".
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from spinnet_jax.cli import register as cli
from spinnet_jax.descriptor import input_checks
from spinnet_jax.descriptor.presets import PRESETS
from spinnet_jax.storage import io

FOOT = 0.3048



@pytest.fixture(scope="module")
def kitti_scan(shared_dir):
  return io.read_point_cloud(shared_dir / "data" / "kitti_lidar_overlapnet_demo" / "000000.npz")


def test_the_unit_check_reads_the_spacing_of_one_real_scan_in_three_units(kitti_scan):
  """A KITTI scan in metres, millimetres and feet: the check says what it measured (the spacing,
  with its value) and what to pass, gives the same answer for two crops of one cloud, and never
  offers a unit to a cloud already converted."""
  kitti, indoor = PRESETS["kitti"], PRESETS["3dmatch"]
  assert cli.scale_warning(kitti_scan, kitti) is None
  assert cli.scale_warning(kitti_scan, indoor) is None
  millimetres = cli.scale_warning(kitti_scan * 1000, kitti, "source scan.ply")
  spacing = re.search(r"points are ([\d.]+) units apart \(the median nearest-neighbour spacing",
                      millimetres)
  assert spacing and 10 < float(spacing.group(1)) < 100, millimetres  # KITTI: 3 cm
  assert "support radii of preset kitti (R = 2 m)" in millimetres
  # Every unit that would fit, in a fixed order: the spacing cannot tell which one is right.
  options = millimetres.split("give its unit: ")[1].split(". If")[0].rstrip(".").split("; ")
  assert "millimetres: divide the coordinates by 1000 (--units mm, or --scale 0.001)" in options
  assert not any(o.startswith("feet") for o in options), options  # 10 m apart in feet
  for crop in (kitti_scan[:, 0] < 0, kitti_scan[:, 0] >= 0):  # two halves give the same advice
    half = cli.scale_warning(kitti_scan[crop] * 1000, kitti)
    assert half.split("give its unit: ")[1] == millimetres.split("give its unit: ")[1], half
  # In feet the spacing still fits the KITTI radius; for the 3DMatch radius feet are offered.
  assert cli.scale_warning(kitti_scan / FOOT, kitti) is None
  feet = cli.scale_warning(kitti_scan / FOOT, indoor)
  assert "feet: multiply the coordinates by 0.3048 (--units ft or --units us-ft" in feet, feet
  # A user who converted the feet (--units ft, --scale 0.3048) is not told about units again.
  for given in ("--units ft", "--scale 0.3048"):
    assert cli.scale_warning(kitti_scan, indoor, units=given) is None
  sparse = cli.scale_warning(kitti_scan[::40], indoor, units="--units ft")
  assert sparse and "after --units ft" in sparse and "give its unit" not in sparse
  assert "looks like" not in sparse and "choose a preset for larger scenes" in sparse.lower()
  assert "kitti (R = 2 m)" in sparse


def test_the_unit_check_documents_its_measure():
  scale = input_checks.measure_scale(np.random.default_rng(0).uniform(0, 1, (2000, 3)), 0.3)
  assert scale.voxel == pytest.approx(0.03) and 0 < scale.spacing < 0.1
  assert "median" in input_checks.point_spacing.__doc__
