"""ETH (Pomerleau et al. 2012) test scenes as distributed with the 3DSmoothNet/PerfectMatch data.

Layout under the data root, for each of gazebo_summer, gazebo_winter, wood_autmn, wood_summer
(the spelling of the distributed folder):

  <scene>/Hokuyo_<i>.ply
  <scene>/gt.log                                   (i j N, then a 4x4 M with x_i = M x_j)
  <scene>/01_Keypoints/Hokuyo_<i>_Keypoints.txt    (0-based indices into Hokuyo_<i>.ply)

ETH has no gt.info, so it reports FMR and IR (docs/model.md section 5), with the `eth` preset
(3DMatch weights at R = 0.80 m).
"""

from __future__ import annotations

import logging
import pathlib
from typing import Iterable, Optional

import numpy as np

from spinnet_jax.storage import io
from spinnet_jax.datasets.base import (DatasetLayoutError, FragmentPair, RegistrationDataset,
                                       sample_keypoints, subsample_keypoints)
from spinnet_jax.datasets.threedmatch import read_gt_log
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

SCENES = ("gazebo_summer", "gazebo_winter", "wood_autmn", "wood_summer")


class ETH(RegistrationDataset):
  """The ETH test pairs of the scenes found under `root`."""

  name = "eth"
  default_preset = "eth"
  success_criterion = "none"

  def __init__(self, root, *, scenes: Optional[Iterable[str]] = None, seed: int = 0):
    self.root = pathlib.Path(root)
    if scenes is None:
      scenes = [s for s in SCENES if (self.root / s / "gt.log").exists()]
      if not scenes:
        raise DatasetLayoutError(_layout_message(self.root, f"none of {', '.join(SCENES)} has a "
                                                 "gt.log"))
    pairs, missing = [], []
    for scene in scenes:
      for i, j, _, matrix in read_gt_log(self.root / scene / "gt.log"):
        source, target = f"Hokuyo_{j}", f"Hokuyo_{i}"
        for name in (source, target):
          if not (self.root / scene / f"{name}.ply").exists():
            missing.append(f"{scene}/{name}.ply")
        pairs.append(FragmentPair(scene=scene, source=source, target=target, transform=matrix,
                                  registration_eligible=False))
    if missing:
      shown = sorted(set(missing))
      raise DatasetLayoutError(_layout_message(
          self.root,
          f"{len(shown)} scans listed in gt.log are missing, e.g. {', '.join(shown[:5])}"))
    super().__init__(pairs, seed=seed)
    without = sorted({s for s, n in self.fragments if self._keypoint_file(s, n) is None})
    if without:
      logger.info("ETH: no keypoint files in %s; sampling --num_keypoints random points.",
                   ", ".join(without))
    self.keypoint_source = ("01_Keypoints/Hokuyo_<i>_Keypoints.txt index files, seeded subset"
                            if not without else
                            f"seeded random points (no keypoint files in {', '.join(without)})")

  def _keypoint_file(self, scene, name) -> Optional[pathlib.Path]:
    path = self.root / scene / "01_Keypoints" / f"{name}_Keypoints.txt"
    return path if path.exists() else None

  def load_points(self, key):
    scene, name = key
    return io.read_point_cloud(self.root / scene / f"{name}.ply")

  def keypoints(self, key, points, num_keypoints):
    seed = self.seed_of(key, points)
    path = self._keypoint_file(*key)
    if path is None:
      return sample_keypoints(points, num_keypoints, seed=seed)
    indices = np.loadtxt(path, dtype=np.int64, ndmin=1)
    if indices.size and (indices.min() < 0 or indices.max() >= len(points)):
      raise InputError(f"{path}: keypoint index {indices.max()} is out of range for a scan of "
                       f"{len(points)} points.")
    return subsample_keypoints(points[indices], num_keypoints, seed)


def _layout_message(root: pathlib.Path, problem: str) -> str:
  return (f"{root} does not match the ETH layout of the 3DSmoothNet data: {problem}. Expected "
          "<scene>/Hokuyo_<i>.ply, <scene>/gt.log and <scene>/01_Keypoints/"
          "Hokuyo_<i>_Keypoints.txt for the scenes " + ", ".join(SCENES) + ".")
