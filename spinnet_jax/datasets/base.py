"""Registration benchmarks as one interface: fragments, ground-truth pairs and keypoints.

Every data set (3DMatch/3DLoMatch and its rotated variant, ETH, KITTI odometry, the embedded
synthetic scenes) exposes the same `RegistrationDataset` surface to the protocol runner in
`spinnet_jax.evaluation.runner`: a list of `FragmentPair`s whose `transform` maps the source
fragment into the target fragment's frame (x_tgt = T x_src), a loader for a fragment's points, and a
keypoint source (the benchmark's own files, or a seeded random draw that says so).
"""

from __future__ import annotations

import dataclasses
import logging
import zlib
from typing import Iterable, Optional

import numpy as np

from spinnet_jax.keypoints import KeypointSpec, cloud_seed, sample_keypoints
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

FragmentKey = tuple[str, str]  # (scene, fragment name)


@dataclasses.dataclass(frozen=True)
class FragmentPair:
  """One ground-truth pair of a benchmark.

  Attributes:
    scene: scene (or KITTI sequence) the two fragments belong to.
    source: source fragment name (e.g. "cloud_bin_5").
    target: target fragment name.
    transform: (4, 4) ground truth with x_target = T[:3, :3] @ x_source + T[:3, 3].
    information: (6, 6) gt.info information matrix for the registration-recall RMSE, or None.
    information_frame: (4, 4) rigid map from the frame `information` was computed in to the
      current source frame (identity unless the fragments were moved, as in 3dmatch_rotated).
    overlap: overlap ratio when known.
    registration_eligible: whether the pair counts towards registration recall (the 3DMatch
      benchmark leaves out consecutive fragments, j = i + 1).
    refined: `transform` is already ICP-refined (a KITTI icp/ file), so the published protocol
      does not refine it again.
  """

  scene: str
  source: str
  target: str
  transform: np.ndarray
  information: Optional[np.ndarray] = None
  information_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
  overlap: Optional[float] = None
  registration_eligible: bool = True
  refined: bool = False

  @property
  def source_key(self) -> FragmentKey:
    return (self.scene, self.source)

  @property
  def target_key(self) -> FragmentKey:
    return (self.scene, self.target)

  @property
  def name(self) -> str:
    return f"{self.scene}/{self.source}->{self.target}"


class DatasetLayoutError(FileNotFoundError):
  """A data folder does not match the layout a reader expects; the message lists that layout."""


def fragment_seed(seed: int, key: FragmentKey) -> int:
  """A per-fragment seed that does not depend on iteration order or Python's hash salt."""
  return (int(seed) * 1_000_003 + zlib.crc32("/".join(key).encode())) % (2**32)


class RegistrationDataset:
  """Base class: subclasses fill `pairs` and implement `load_points`.

  Attributes:
    name: data set name as `evaluate.py --dataset` spells it.
    default_preset: the preset whose geometry fits the data's scale.
    pairs: the ground-truth pairs, in benchmark order.
    keypoint_source: a sentence saying where keypoints come from (printed with the protocol).
    success_criterion: "rmse" (3DMatch information matrix) or "rte_rre" (KITTI thresholds).
  """

  name = "dataset"
  default_preset = "3dmatch"
  success_criterion = "rmse"

  def __init__(self, pairs: Iterable[FragmentPair], *, seed: int = 0):
    self.pairs = list(pairs)
    self.seed = seed
    self.keypoint_source = "random draw of --num_keypoints points per fragment (seeded)"

  @property
  def scenes(self) -> list[str]:
    return sorted({p.scene for p in self.pairs})

  @property
  def fragments(self) -> list[FragmentKey]:
    """Every fragment some pair uses, in first-use order."""
    seen = {}
    for pair in self.pairs:
      seen.setdefault(pair.source_key, None)
      seen.setdefault(pair.target_key, None)
    return list(seen)

  def load_points(self, key: FragmentKey) -> np.ndarray:
    raise NotImplementedError

  def seed_of(self, key: FragmentKey, points: np.ndarray, seed: Optional[int] = None) -> int:
    """The seed of a fragment's keypoints and patches: `spinnet_jax.keypoints.cloud_seed` of the
    data set's seed (or `seed`) and the fragment's points, the seed `register` and
    `spinnet-describe` draw the same cloud with (so their descriptors are the evaluation's,
    cache hits included)."""
    del key
    return cloud_seed(self.seed if seed is None else seed, points)

  def keypoint_order(self, key: FragmentKey) -> str:
    """Names the sequence of which `keypoints(key, ...)` of any count is a prefix (the
    descriptor cache keeps one entry per sequence and extends it, `storage/descriptor_cache.py`)."""
    return "file" if self.has_keypoint_file(key) else "random"

  def keypoints(self, key: FragmentKey, points: np.ndarray, num_keypoints: int, *,
                replace: bool = False) -> np.ndarray:
    """Keypoints of one fragment; the default is a seeded random draw from its points.

    The draw is nested (`spinnet_jax.sample_keypoints`): a smaller count is a prefix of a larger
    one. `replace` draws exactly `num_keypoints` with replacement, in draw order, as the
    published KITTI script does (`np.random.choice(N, 5000)`); data sets with keypoint files need
    not accept it.
    """
    seed = self.seed_of(key, points)
    if replace:
      rng = np.random.default_rng(seed)
      return points[rng.choice(points.shape[0], size=int(num_keypoints), replace=True)]
    return sample_keypoints(points, num_keypoints, seed=seed)

  def has_keypoint_file(self, key: FragmentKey) -> bool:
    """Whether the fragment's keypoints come from the benchmark's own file (not sampled)."""
    del key
    return False

  def describe_protocol(self) -> dict:
    """What a results file must record about this data set."""
    return {"dataset": self.name, "num_pairs": len(self.pairs), "scenes": self.scenes,
            "keypoint_source": self.keypoint_source,
            "success_criterion": self.success_criterion}


def subsample_keypoints(keypoints: np.ndarray, num_keypoints: int, seed: int) -> np.ndarray:
  """A seeded random subset of a benchmark's keypoint list (SpinNet's 250..2500 settings)."""
  if num_keypoints >= keypoints.shape[0]:
    if num_keypoints > keypoints.shape[0]:
      logger.info("Asked for %d keypoints, the keypoint file has %d: using all of them.",
                   num_keypoints, keypoints.shape[0])
    return keypoints
  return sample_keypoints(keypoints, num_keypoints, seed=seed)


def random_rotation(seed: int) -> np.ndarray:
  """A uniformly random rotation (3, 3) from SO(3), from a normalised Gaussian quaternion."""
  q = np.random.default_rng(seed).normal(size=4)
  w, x, y, z = q / np.linalg.norm(q)
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
  ])


class RotatedDataset(RegistrationDataset):
  """Wraps a data set and rotates every fragment about its origin by a seeded random rotation.

  The ground truth becomes R_tgt T R_src^-1; the rotation about the origin keeps SpinNet's
  sensor-at-origin orientation of the reference axis meaningful (docs/model.md section 2).
  """

  def __init__(self, base: RegistrationDataset, *, seed: int = 0):
    self.base = base
    self.name = base.name + "_rotated"
    self.default_preset = base.default_preset
    self.success_criterion = base.success_criterion
    self.rotations = {key: _homogeneous(random_rotation(fragment_seed(seed + 7919, key)))
                      for key in base.fragments}
    pairs = []
    for p in base.pairs:
      rs, rt = self.rotations[p.source_key], self.rotations[p.target_key]
      pairs.append(dataclasses.replace(p, transform=rt @ p.transform @ rs.T,
                                       information_frame=rs @ p.information_frame))
    super().__init__(pairs, seed=base.seed)
    self.keypoint_source = base.keypoint_source + "; rotated with the fragment"

  def load_points(self, key):
    return self.base.load_points(key) @ self.rotations[key][:3, :3].T

  def has_keypoint_file(self, key):
    return self.base.has_keypoint_file(key)

  def keypoint_order(self, key):
    return self.base.keypoint_order(key)

  def seed_of(self, key, points, seed=None):
    # The unrotated fragment's seed: the same scan order and keypoints as 3dmatch, rotated.
    del points
    return self.base.seed_of(key, self.base.load_points(key), seed)

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    # The base's keypoints on the unrotated cloud, moved with it: same surface points as 3dmatch.
    del points
    rotation = self.rotations[key][:3, :3]
    extra = {"replace": True} if replace else {}
    base_keypoints = self.base.keypoints(key, self.base.load_points(key), num_keypoints, **extra)
    return base_keypoints @ rotation.T

  def describe_protocol(self):
    protocol = self.base.describe_protocol()
    protocol.update(dataset=self.name, rotation="the project's own (the official code has no "
                    "rotated-3DMatch script): per fragment, a uniform SO(3) rotation about its "
                    "origin from a normalised Gaussian quaternion, seeded by fragment_seed(seed "
                    "+ 7919, fragment); ground truth adjusted")
    return protocol


def _homogeneous(rotation: np.ndarray) -> np.ndarray:
  out = np.eye(4)
  out[:3, :3] = rotation
  return out


class ScaledDataset(RegistrationDataset):
  """Wraps a data set and multiplies every fragment by `scale` about its origin (`--scale`).

  For data in other units than the presets' metres (millimetres: scale 0.001). The ground-truth
  translations scale with the points, rotations do not; a gt.info matrix is rescaled so that the
  registration-recall RMSE comes out in the new units (x = (t, q) gets t * scale, so the
  translation-rotation blocks take `scale` and the rotation block `scale**2`).
  """

  def __init__(self, base: RegistrationDataset, scale: float):
    if not np.isfinite(scale) or scale <= 0:
      raise InputError(f"--scale {scale}: give a positive factor (0.001 turns millimetres into "
                       "metres).")
    self.base, self.scale = base, float(scale)
    self.name = base.name
    self.default_preset = base.default_preset
    self.success_criterion = base.success_criterion
    blocks = np.diag([1.0, 1.0, 1.0, scale, scale, scale])
    pairs = []
    for p in base.pairs:
      transform = np.array(p.transform, np.float64)
      transform[:3, 3] *= scale
      frame = np.array(p.information_frame, np.float64)
      frame[:3, 3] *= scale
      information = None if p.information is None else blocks @ p.information @ blocks
      pairs.append(dataclasses.replace(p, transform=transform, information=information,
                                       information_frame=frame))
    super().__init__(pairs, seed=base.seed)
    self.keypoint_source = base.keypoint_source

  def load_points(self, key):
    return self.base.load_points(key) * np.float32(self.scale)

  def has_keypoint_file(self, key):
    return self.base.has_keypoint_file(key)

  def keypoint_order(self, key):
    return self.base.keypoint_order(key)

  def seed_of(self, key, points, seed=None):
    # The unscaled fragment's seed, so the scaled data set cuts the same patches.
    del points
    return self.base.seed_of(key, self.base.load_points(key), seed)

  def keypoints(self, key, points, num_keypoints, **kwargs):
    del points
    return self.base.keypoints(key, self.base.load_points(key), num_keypoints,
                               **kwargs) * self.scale

  def describe_protocol(self):
    protocol = self.base.describe_protocol()
    protocol.update(scale=self.scale)
    return protocol


class ResampledDataset(RegistrationDataset):
  """Wraps a data set and chooses every fragment's keypoints by a `KeypointSpec` instead.

  `evaluate.py --keypoints` uses it. A file spec is a path template with `{scene}` and
  `{fragment}` fields (one file of indices or coordinates per fragment).
  """

  def __init__(self, base: RegistrationDataset, spec: KeypointSpec, *, template: str = ""):
    self.base = base
    self.spec = spec
    self.template = template
    self.name = base.name
    self.default_preset = base.default_preset
    self.success_criterion = base.success_criterion
    super().__init__(base.pairs, seed=base.seed)
    self.keypoint_source = (f"--keypoints files {template}" if template else
                            f"--keypoints {spec} per fragment "
                            "(seeded; spinnet_jax.sample_keypoints)")

  def load_points(self, key):
    return self.base.load_points(key)

  def seed_of(self, key, points, seed=None):
    return self.base.seed_of(key, points, seed)

  def keypoint_order(self, key):
    return f"file:{self.template}" if self.template else self.spec.order

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    """The spec's keypoints of one fragment.

    A file template reads the fragment's file, and a `num_keypoints` smaller than the file takes
    a seeded subset of it (as the benchmarks' own keypoint files). A sampling spec draws its own
    count; `replace` (the published KITTI draw) applies to `random` specs, which then draw their
    count with replacement, and is ignored by `voxel` and `fps`, whose points are distinct by
    construction.
    """
    seed = self.seed_of(key, points)
    if self.template:
      from spinnet_jax.keypoints import read_keypoint_file  # pylint: disable=g-import-not-at-top
      keypoints = read_keypoint_file(self.template.format(scene=key[0], fragment=key[1]), points)
      return subsample_keypoints(keypoints, num_keypoints, seed)
    if replace and self.spec.method == "random":
      return super().keypoints(key, points, self.spec.count, replace=True)
    return self.spec.sample(points, seed=seed)

  def has_keypoint_file(self, key):
    return bool(self.template)

  def describe_protocol(self):
    protocol = self.base.describe_protocol()
    protocol.update(keypoint_source=self.keypoint_source)
    return protocol
