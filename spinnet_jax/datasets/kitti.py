"""KITTI odometry: Velodyne scans, poses, calibration, and the standard registration test pairs.

Layout (as KITTI distributes it): `sequences/<seq>/velodyne/<frame>.bin` (N x 4 float32),
`sequences/<seq>/calib.txt` (its `Tr:` line maps Velodyne into the left camera, cam0) and
`poses/<seq>.txt` (one 3 x 4 row-major cam0-to-world pose per frame). The test pairs follow the
protocol FCGF, D3Feat and SpinNet share: sequences 8-10; from each current frame, the frame just
before the first one (within the next 100) whose camera is more than 10 m away; the next search
starts after it; pair (8, 15, 58) is dropped as known-bad. Ground truth comes from the poses, or
from an `icp/<seq>_<t0>_<t1>.npy` cache of ICP-refined transforms where one is present (the poses
alone are off by decimetres); `--protocol published` computes the refinement where it is not
(`spinnet_jax.registration.ground_truth`). Pair transforms map the first frame's scan into the
second's.
"""

from __future__ import annotations

import logging
import pathlib
from typing import Iterable, Sequence

import numpy as np

from spinnet_jax.storage import io
from spinnet_jax.datasets.base import DatasetLayoutError, FragmentPair, RegistrationDataset
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

TEST_SEQUENCES = (8, 9, 10)
MIN_DISTANCE = 10.0
SEARCH_WINDOW = 100
KNOWN_BAD_PAIRS = ((8, 15, 58),)


def read_poses(path) -> np.ndarray:
  """Reads a KITTI `poses/<seq>.txt` file into (F, 4, 4) cam0-to-world poses."""
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"KITTI poses file not found: {path}")
  values = np.loadtxt(path, dtype=np.float64, ndmin=2)
  if values.shape[1] != 12:
    raise InputError(f"{path}: each KITTI pose line holds 12 numbers (a 3 x 4 matrix), found "
                     f"{values.shape[1]}.")
  poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
  poses[:, :3, :] = values.reshape(-1, 3, 4)
  return poses


def read_calibration(path) -> dict[str, np.ndarray]:
  """Reads a KITTI odometry `calib.txt`: {"P0".."P3": (3, 4), "Tr": (4, 4) Velodyne-to-cam0}."""
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"KITTI calibration file not found: {path}")
  calib = {}
  for line in path.read_text().splitlines():
    if ":" not in line:
      continue
    name, values = line.split(":", 1)
    numbers = np.array(values.split(), dtype=np.float64)
    if numbers.size != 12:
      continue
    calib[name.strip()] = numbers.reshape(3, 4)
  if "Tr" not in calib:
    raise InputError(f"{path}: no 'Tr:' line (the Velodyne-to-camera transform) found.")
  velodyne_to_cam0 = np.eye(4)
  velodyne_to_cam0[:3, :] = calib["Tr"]
  calib["Tr"] = velodyne_to_cam0
  return calib


def velodyne_poses(camera_poses: np.ndarray, velodyne_to_cam0: np.ndarray) -> np.ndarray:
  """(F, 4, 4) Velodyne-to-world poses from cam0-to-world poses and the calibration `Tr`."""
  return camera_poses @ velodyne_to_cam0


def relative_transform(velodyne_poses_: np.ndarray, source: int, target: int) -> np.ndarray:
  """The (4, 4) transform taking scan `source` into scan `target`'s Velodyne frame."""
  return np.linalg.inv(velodyne_poses_[target]) @ velodyne_poses_[source]


def test_pair_frames(camera_positions: np.ndarray, frames: Sequence[int] | None = None,
                     *, min_distance: float = MIN_DISTANCE,
                     window: int = SEARCH_WINDOW) -> list[tuple[int, int]]:
  """The (t0, t1) frame pairs of one sequence under the standard KITTI registration protocol.

  Args:
    camera_positions: (F, 3) camera centres, one per frame, from the poses file.
    frames: frame ids that have a scan (default: all F).
    min_distance: the distance that ends each search (10 m).
    window: how many frames ahead the search looks (100).

  Returns:
    List of (t0, t1) pairs, t0 < t1.
  """
  available = set(range(len(camera_positions)) if frames is None else frames)
  pairs = []
  current = min(available) if available else 0
  last = max(available) if available else -1
  while current <= last:
    if current not in available:
      current += 1
      continue
    ahead = camera_positions[current:current + window]
    far = np.flatnonzero(np.linalg.norm(ahead - camera_positions[current], axis=1) > min_distance)
    if far.size == 0:
      current += 1
      continue
    # The frame before the first one past min_distance (3DFeatNet's choice, kept by FCGF/SpinNet).
    following = current + int(far[0]) - 1
    if following > current and following in available:
      pairs.append((current, following))
      current = following + 1
    else:
      current += 1
  return pairs


class KITTIOdometry(RegistrationDataset):
  """KITTI odometry registration pairs (docs/model.md section 5: RTE < 2 m and RRE < 5 degrees)."""

  name = "kitti"
  default_preset = "kitti"
  success_criterion = "rte_rre"

  def __init__(self, root, *, sequences: Iterable[int] = TEST_SEQUENCES, seed: int = 0,
               max_pairs: int | None = None):
    self.root = pathlib.Path(root)
    _check_layout(self.root, sequences)
    pairs = []
    icp_dir = self.root / "icp"
    num_icp = 0
    for seq in sequences:
      seq_dir = self.root / "sequences" / f"{seq:02d}"
      poses = read_poses(self.root / "poses" / f"{seq:02d}.txt")
      calib = read_calibration(seq_dir / "calib.txt")
      velo = velodyne_poses(poses, calib["Tr"])
      frames = sorted(int(p.stem) for p in (seq_dir / "velodyne").glob("*.bin"))
      frames = [f for f in frames if f < len(poses)]
      for t0, t1 in test_pair_frames(poses[:, :3, 3], frames):
        if (seq, t0, t1) in KNOWN_BAD_PAIRS:
          continue
        transform = relative_transform(velo, t0, t1)
        cached = icp_dir / f"{seq}_{t0}_{t1}.npy"
        if cached.exists():
          transform = np.load(cached)
          num_icp += 1
        pairs.append(FragmentPair(scene=f"{seq:02d}", source=f"{t0:06d}", target=f"{t1:06d}",
                                  transform=transform, refined=cached.exists()))
    if max_pairs is not None:
      pairs = pairs[:max_pairs]
    if not pairs:
      raise DatasetLayoutError(f"{self.root}: no KITTI test pairs (frames at least "
                               f"{MIN_DISTANCE:g} m apart) in sequences {list(sequences)}.")
    super().__init__(pairs, seed=seed)
    self.ground_truth = (f"ICP-refined from {icp_dir} for {num_icp} of {len(pairs)} pairs"
                         if num_icp else "KITTI poses (no icp/ cache found)")
    if not num_icp:
      logger.warning("KITTI: no icp/ cache under %s; ground truth comes from the raw poses, "
                      "which are only good to a few decimetres (--protocol published refines "
                      "them with the KITTI script's ICP).", self.root)

  def load_points(self, key):
    scene, frame = key
    return io.read_point_cloud(self.root / "sequences" / scene / "velodyne" / f"{frame}.bin")

  def describe_protocol(self):
    protocol = super().describe_protocol()
    protocol.update(ground_truth=self.ground_truth,
                    pair_rule=f"frames about {MIN_DISTANCE:g} m apart (search window "
                              f"{SEARCH_WINDOW}), known-bad {list(KNOWN_BAD_PAIRS)} dropped")
    return protocol


def _check_layout(root: pathlib.Path, sequences: Iterable[int]) -> None:
  missing = []
  for seq in sequences:
    for required in (root / "poses" / f"{seq:02d}.txt",
                     root / "sequences" / f"{seq:02d}" / "calib.txt",
                     root / "sequences" / f"{seq:02d}" / "velodyne"):
      if not required.exists():
        missing.append(str(required.relative_to(root)))
  if missing:
    raise DatasetLayoutError(
        f"{root} does not look like KITTI odometry; missing: {', '.join(missing)}. Expected "
        "sequences/<seq>/velodyne/<frame>.bin, sequences/<seq>/calib.txt and poses/<seq>.txt "
        "(optionally icp/<seq>_<t0>_<t1>.npy with ICP-refined transforms).")
