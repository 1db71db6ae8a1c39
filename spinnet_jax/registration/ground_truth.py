"""KITTI-style ground truth refined as `KITTI/Test/test_kitti.py` refines it, cached per pair.

The script moves the first scan by the pose-derived transform M, runs open3d's point-to-point ICP
from the identity onto the second scan (0.10 m, at most 400 iterations, on the raw scans), and
keeps M2 = M @ T_icp as the ground truth. That product applies the ICP correction, found in the
second scan's frame, on the first scan's side (T_icp @ M would compose them in order); the
published figures were scored against M2, so it is kept. Refined transforms are cached as .npy
files keyed by both clouds, M and these settings; a pair whose data set already gives a refined
transform (a KITTI `icp/` file, `FragmentPair.refined`) is left as it is.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import pathlib
from typing import Optional

import numpy as np

from spinnet_jax import files
from spinnet_jax.registration import metrics

logger = logging.getLogger(__name__)

ICP_DISTANCE = 0.10  # metres, test_kitti.py
ICP_ITERATIONS = 400
_SETTINGS = f"test_kitti.py-icp|point-to-point|{ICP_DISTANCE}|{ICP_ITERATIONS}|M@T_icp"


def script_icp(source_points: np.ndarray, target_points: np.ndarray,
               transform: np.ndarray) -> np.ndarray:
  """M2 = M @ T_icp, with T_icp the ICP of M-moved `source_points` onto `target_points`."""
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top  (open3d)
  moved = metrics.transform_points(transform, np.asarray(source_points, np.float64))
  icp = alignment.refine_with_icp(moved, target_points, np.eye(4),
                                  distance_threshold=ICP_DISTANCE,
                                  max_iterations=ICP_ITERATIONS)
  return np.asarray(transform, np.float64) @ icp.transform


def cache_key(source_points: np.ndarray, target_points: np.ndarray,
              transform: np.ndarray) -> str:
  h = hashlib.sha256(_SETTINGS.encode())
  for array in (source_points, target_points, transform):
    h.update(np.ascontiguousarray(array, np.float64).tobytes())
  return h.hexdigest()[:32]


def refine_pairs(dataset, cache_dir: Optional[pathlib.Path]) -> tuple[list, str]:
  """The data set's pairs with refined ground truth, and a sentence saying where it came from."""
  out, computed, cached, given = [], 0, 0, 0
  for pair in dataset.pairs:
    if pair.refined:
      out.append(pair)
      given += 1
      continue
    source, target = dataset.load_points(pair.source_key), dataset.load_points(pair.target_key)
    path = None
    if cache_dir is not None:
      path = pathlib.Path(cache_dir) / f"{cache_key(source, target, pair.transform)}.npy"
    refined = _read(path)
    if refined is None:
      refined = script_icp(source, target, pair.transform)
      _write(path, refined)
      computed += 1
    else:
      cached += 1
    moved = metrics.translation_error(refined, pair.transform)
    logger.info("%s: ICP ground truth moved the pose-derived one by %.3f m, %.3f deg.", pair.name,
                moved, metrics.rotation_error_deg(refined, pair.transform))
    out.append(dataclasses.replace(pair, transform=refined, refined=True))
  source = (f"refined by test_kitti.py's ICP ({ICP_DISTANCE:g} m, {ICP_ITERATIONS} iterations, "
            f"M @ T_icp): {computed} computed, {cached} from the cache"
            + (f", {given} given by the data set" if given else ""))
  return out, source


def _read(path: Optional[pathlib.Path]) -> Optional[np.ndarray]:
  if path is None or not path.exists():
    return None
  try:
    value = np.load(path, allow_pickle=False)
  except (OSError, ValueError, EOFError) as e:
    logger.warning("ICP ground truth %s is unreadable (%s); recomputing it.", path, e)
    return None
  if value.shape != (4, 4) or not np.isfinite(value).all():
    logger.warning("ICP ground truth %s is not a finite 4x4 matrix; recomputing it.", path)
    return None
  return value


def _write(path: Optional[pathlib.Path], value: np.ndarray) -> None:
  if path is None:
    return
  files.write_npy(path, value)  # atomic, so evaluations can share the folder
