"""Registration end to end: describe each cloud once, match, RANSAC, ICP, and a verdict.

`register(source, target)` aligns one pair; `register_many(clouds, pairs)` aligns many pairs (or
a sequence, each scan onto the previous one, with the chained poses) and describes every cloud
once, however many pairs it is in, optionally through the on-disk descriptor cache that
`evaluate.py` uses. Every result carries a `spinnet_jax.verdict.Verdict`: the calibrated
probability that the transform is within the benchmark's success thresholds. The geometry
(RANSAC, ICP, FPFH, errors) lives in `spinnet_jax.registration`; this module sits above it and
above the descriptor API.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Optional, Sequence

import numpy as np

from spinnet_jax import metrics, registration, verdict as verdict_lib
from spinnet_jax.registration import RegistrationError
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)
ICP_METHODS = ("point_to_point", "point_to_plane")


@dataclasses.dataclass(frozen=True)
class Registration:
  """What `register` found.

  Attributes:
    transform: (4, 4), source into target frame (x_tgt = T x_src).
    fitness: share of the voxel-downsampled source within 2 voxels of the target after the move.
    inlier_rmse: RMS distance of those points, in the clouds' units.
    num_matches: mutual nearest-neighbour matches of the descriptors.
    ransac_transform: RANSAC's estimate before ICP.
    ransac_fitness: RANSAC's fitness on the keypoints.
    source_keypoints: (Ks, 3) keypoints of the source.
    target_keypoints: (Kt, 3) keypoints of the target.
    verdict: how far to trust `transform` (`verdict.probability`, `verdict.likely_correct`).
    matches: (M, 2) the mutual matches (source keypoint index, target keypoint index).
    timings: seconds per stage ("describe_source", "describe_target", "match", "ransac",
      "icp", "verdict"); a cloud described before (register_many) shows 0.
  """

  transform: np.ndarray
  fitness: float
  inlier_rmse: float
  num_matches: int
  ransac_transform: np.ndarray
  ransac_fitness: float
  source_keypoints: np.ndarray
  target_keypoints: np.ndarray
  verdict: Optional[verdict_lib.Verdict] = None
  matches: Optional[np.ndarray] = None
  timings: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class DescribedCloud:
  """One cloud, described once: its keypoints, descriptors and voxel-downsampled points."""

  points: np.ndarray
  keypoints: np.ndarray
  descriptors: np.ndarray
  down: np.ndarray
  seconds: float
  cached: bool = False


def _keypoint_pair(keypoints, source: np.ndarray, target: np.ndarray,
                   seed: int) -> tuple[np.ndarray, np.ndarray]:
  """(source, target) keypoints from a spec string, "SRC_FILE,TGT_FILE" or a pair of arrays."""
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  if isinstance(keypoints, (str, keypoints_lib.KeypointSpec)):
    text = str(keypoints)
    if isinstance(keypoints, str) and "," in text:
      files = [s.strip() for s in text.split(",")]
      if len(files) != 2:
        raise InputError(f"keypoints {text!r}: give two files, 'SOURCE_FILE,TARGET_FILE'.")
      return (keypoints_lib.read_keypoint_file(files[0], source),
              keypoints_lib.read_keypoint_file(files[1], target))
    spec = _spec(keypoints)
    return spec.sample(source, seed=seed), spec.sample(target, seed=seed + 1)
  try:
    kp_source, kp_target = keypoints
  except (TypeError, ValueError):
    raise InputError("keypoints must be a spec string ('random:1000', 'voxel:0.05:1000', "
                     "'fps:1000') or a pair (source_keypoints, target_keypoints) of (K, 3) "
                     "arrays.") from None
  return np.asarray(kp_source, np.float64), np.asarray(kp_target, np.float64)


def _spec(keypoints):
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  spec = keypoints if isinstance(keypoints, keypoints_lib.KeypointSpec) else \
      keypoints_lib.parse_spec(str(keypoints))
  if spec.method == "file":
    raise InputError(f"keypoints {str(keypoints)!r}: one file cannot hold the keypoints of two "
                     "clouds; give 'SOURCE_FILE,TARGET_FILE' or a method such as 'random:1000'.")
  return spec


def _sensors(sensor) -> tuple[np.ndarray, np.ndarray]:
  """(source sensor, target sensor): None is the origin, one (3,) position is both, or (2, 3)."""
  if sensor is None:
    return np.zeros(3), np.zeros(3)
  array = np.asarray(sensor, np.float64)
  if array.shape == (3,):
    return array, array
  if array.shape == (2, 3):
    return array[0], array[1]
  raise InputError(f"sensor must be (x, y, z) for both clouds or ((x, y, z), (x, y, z)) for "
                   f"source and target, got shape {array.shape}.")


def _icp_method(icp) -> Optional[str]:
  if icp is True:
    return "point_to_point"
  if icp is False or icp is None:
    return None
  if icp not in ICP_METHODS:
    raise InputError(f"icp={icp!r}: give True, False, or one of {', '.join(ICP_METHODS)}.")
  return icp


class _Describer:
  """Describes clouds with one loaded model, through an optional on-disk descriptor cache."""

  def __init__(self, model, *, preset=None, batch_size=None, precision="float32",
               cache_dir=None):
    from spinnet_jax import model as model_lib  # pylint: disable=g-import-not-at-top (imports JAX)
    from spinnet_jax import network  # pylint: disable=g-import-not-at-top
    network.check_precision(precision)  # before any keypoint is drawn
    self.model = model_lib.load_pretrained(model, preset=preset)
    self.preset = self.model.preset
    self.voxel = self.preset.support_radius / 12  # 2.5 cm at 3DMatch's radius
    self.batch_size, self.precision = batch_size, precision
    self.cache, self._backend = None, None
    if cache_dir is not None:
      from spinnet_jax import evaluation, evaluation_cache  # pylint: disable=g-import-not-at-top
      self.cache = evaluation_cache.DescriptorCache(cache_dir)
      self._backend = evaluation.spinnet_backend(self.model, batch_size=batch_size,
                                                 precision=precision)

  def __call__(self, points: np.ndarray, keypoints: np.ndarray, seed: int,
               sensor: np.ndarray) -> DescribedCloud:
    from spinnet_jax import api  # pylint: disable=g-import-not-at-top
    from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
    start = time.perf_counter()
    describe = lambda p, k, s: np.asarray(api.describe(
        p, k, model=self.model, seed=s, sensor=sensor, batch_size=self.batch_size,
        precision=self.precision))
    cached = False
    if self.cache is None:
      descriptors = describe(points, keypoints, seed)
    else:
      from spinnet_jax import evaluation  # pylint: disable=g-import-not-at-top
      # The sensor changes the descriptors, so it is part of the cache key (none: evaluate.py's).
      where = "" if not np.any(sensor) else "|sensor=" + ",".join(f"{v:.9g}" for v in sensor)
      backend = evaluation.DescriptorBackend(
          identity=self._backend.identity + where, describe=describe, name="spinnet",
          preset=self.preset, precision=self.precision)
      hits = self.cache.hits
      descriptors = self.cache.get_or_compute(backend, points, keypoints, seed)
      cached = self.cache.hits > hits
    down = keypoints_lib.sample_keypoints(points, len(points), "voxel", voxel_size=self.voxel)
    return DescribedCloud(points, keypoints, descriptors, down, time.perf_counter() - start,
                          cached)


def _align(source: DescribedCloud, target: DescribedCloud, *, preset, seed: int, icp,
           ransac_iterations: int) -> Registration:
  """Matches two described clouds, runs RANSAC and ICP, and judges the result."""
  radius = preset.support_radius
  voxel = radius / 12
  timings = {}
  start = time.perf_counter()
  matches = metrics.mutual_nearest_neighbours(source.descriptors, target.descriptors)
  timings["match"] = time.perf_counter() - start
  advice = (f" Check that the clouds overlap and are in metres (support radius {radius:g} m), "
            "give each cloud's sensor position if it is not at the origin, or try more keypoints "
            "(e.g. keypoints='random:5000').")
  if len(matches) < 3:
    raise RegistrationError(f"Registration needs at least 3 mutual descriptor matches, found "
                            f"{len(matches)} among {len(source.keypoints)} and "
                            f"{len(target.keypoints)} keypoints.{advice}")
  start = time.perf_counter()
  ransac = registration.ransac_on_correspondences(
      source.keypoints, target.keypoints, matches, distance_threshold=radius / 6,
      max_iterations=ransac_iterations, seed=seed)
  timings["ransac"] = time.perf_counter() - start
  if ransac.fitness <= 0:
    raise RegistrationError(f"RANSAC found no consensus among {len(matches)} mutual matches."
                            f"{advice}")
  logger.info("%d mutual matches; RANSAC fitness %.3f.", len(matches), ransac.fitness)
  start = time.perf_counter()
  transform = ransac.transform
  method = _icp_method(icp)
  if method:
    transform = registration.refine_with_icp(
        source.down, target.down, transform, distance_threshold=2 * voxel,
        point_to_plane=method == "point_to_plane").transform
  timings["icp"] = time.perf_counter() - start
  start = time.perf_counter()
  figures = verdict_lib.measure(source.down, target.down, source.keypoints, target.keypoints,
                                matches, ransac.transform, ransac.fitness, transform,
                                voxel=voxel, inlier_distance=radius / 6)
  judged = verdict_lib.judge(figures, preset)
  timings["verdict"] = time.perf_counter() - start
  return Registration(transform, figures["fitness"], figures["inlier_rmse_voxels"] * voxel,
                      len(matches), ransac.transform, ransac.fitness, source.keypoints,
                      target.keypoints, judged, matches, timings)


def register(source: np.ndarray, target: np.ndarray, *, model="3dmatch", keypoints="random:1000",
             sensor=None, seed: int = 0, icp=True, preset=None,
             ransac_iterations: int = 50_000, batch_size: Optional[int] = None,
             precision: str = "float32", cache_dir=None) -> Registration:
  """Aligns `source` onto `target` with SpinNet descriptors, RANSAC and (optionally) ICP.

  Args:
    source: (N, 3) cloud to move, in metres for the published presets.
    target: (M, 3) cloud that stays.
    model: preset name, weights/checkpoint path or loaded model (see `spinnet_jax.describe`).
    keypoints: a spec ("random:1000", "voxel:0.05:1000", "fps:1000"; see
      `spinnet_jax.sample_keypoints`), "SOURCE_FILE,TARGET_FILE" (indices or coordinates), or a
      pair of (K, 3) arrays.
    sensor: each cloud's sensor position in its own frame (None: the origin); one (x, y, z) for
      both, or a pair. Scans far from their frame's origin need it (see `describe`).
    seed: seeds keypoints, patches and RANSAC.
    icp: refine RANSAC's estimate on the voxel-downsampled clouds: True or "point_to_point",
      "point_to_plane" (normals estimated from the target), or False.
    preset: geometry override; default the model's own preset.
    ransac_iterations: RANSAC iteration budget.
    batch_size: patches per describe call (default: the device's).
    precision: the network's arithmetic, "float32" (default, parity with the published model)
      or "bfloat16" (opt-in, for GPUs; see `spinnet_jax.describe`).
    cache_dir: a descriptor cache folder (as `evaluate.py --cache_dir`); None describes anew.

  Returns:
    A `Registration` with the transform, its fit figures and its `verdict`.

  Raises:
    RegistrationError: fewer than 3 mutual matches, or RANSAC found no consensus; the message
      says what to try.
  """
  _icp_method(icp)
  describer = _Describer(model, preset=preset, batch_size=batch_size, precision=precision,
                         cache_dir=cache_dir)
  source, target = np.asarray(source), np.asarray(target)
  kp_source, kp_target = _keypoint_pair(keypoints, source, target, seed)
  sensor_source, sensor_target = _sensors(sensor)
  described = [describer(source, kp_source, seed, sensor_source),
               describer(target, kp_target, seed + 1, sensor_target)]
  result = _align(*described, preset=describer.preset, seed=seed, icp=icp,
                  ransac_iterations=ransac_iterations)
  result.timings.update(describe_source=described[0].seconds,
                        describe_target=described[1].seconds)
  return result


@dataclasses.dataclass(frozen=True)
class PairResult:
  """One pair of `register_many`: its names, the `Registration` (None if it failed) or the error.

  `pose` (sequences only) maps this pair's source scan into the first scan's frame, the chained
  product of the transforms so far (None once a link of the chain failed).
  """

  source: str
  target: str
  registration: Optional[Registration]
  error: Optional[str] = None
  pose: Optional[np.ndarray] = None


def register_many(clouds, pairs: Optional[Sequence] = None, *, sequence: bool = False,
                  model="3dmatch", keypoints="random:1000", sensors=None, seed: int = 0,
                  icp=True, preset=None, ransac_iterations: int = 50_000,
                  batch_size: Optional[int] = None, precision: str = "float32",
                  cache_dir=None) -> list[PairResult]:
  """Registers many pairs of clouds, describing every cloud once.

  Args:
    clouds: {name: (N, 3) array or file path}, or a list of arrays or paths (named by their
      position, or by the path). Files are read with `spinnet_jax.io.read_point_cloud` when first
      needed.
    pairs: (source name, target name) pairs (list positions for a list); with `sequence`, leave
      it out: each cloud is registered onto the one before it.
    sequence: register clouds[i] onto clouds[i - 1] and chain the poses into the first cloud's
      frame (`PairResult.pose`).
    model, keypoints, seed, icp, preset, ransac_iterations, batch_size, precision, cache_dir:
      as for `register` (a keypoint spec only; cloud n draws its keypoints and patches with
      seed + n, so a pair's keypoints differ from a lone `register` call's).
    sensors: {name: (x, y, z)} sensor positions (default the origin).

  Returns:
    One `PairResult` per pair, in order; a pair that fails carries its error instead of
    stopping the others.
  """
  from spinnet_jax import io  # pylint: disable=g-import-not-at-top
  named = dict(clouds) if isinstance(clouds, dict) else {
      (str(c) if isinstance(c, (str, bytes)) or hasattr(c, "__fspath__") else str(n)): c
      for n, c in enumerate(clouds)}
  names = list(named)
  if sequence:
    if pairs is not None:
      raise InputError("give pairs or sequence=True, not both.")
    pairs = [(names[i], names[i - 1]) for i in range(1, len(names))]
  if pairs is None:
    raise InputError("register_many needs pairs=[(source, target), ...] or sequence=True.")
  pairs = [tuple(names[p] if isinstance(p, int) and not isinstance(clouds, dict) else str(p)
                 for p in pair) for pair in pairs]
  missing = sorted({p for pair in pairs for p in pair} - set(names))
  if missing:
    raise InputError(f"pairs name clouds that were not given: {', '.join(missing[:5])}.")
  spec = _spec(keypoints)
  _icp_method(icp)
  describer = _Describer(model, preset=preset, batch_size=batch_size, precision=precision,
                         cache_dir=cache_dir)
  described: dict[str, DescribedCloud] = {}

  def get(name: str) -> tuple[DescribedCloud, float]:
    if name in described:
      return described[name], 0.0
    cloud = named[name]
    points = np.asarray(io.read_point_cloud(cloud) if isinstance(cloud, (str, bytes)) or
                        hasattr(cloud, "__fspath__") else cloud)
    cloud_seed = seed + names.index(name)
    sensor = np.zeros(3) if not sensors or name not in sensors else np.asarray(sensors[name],
                                                                               np.float64)
    described[name] = describer(points, spec.sample(points, seed=cloud_seed), cloud_seed, sensor)
    logger.info("Described %s once: %d keypoints, %s in %.1f s (%d of %d clouds).", name,
                len(described[name].keypoints),
                "from the cache" if described[name].cached else "computed",
                described[name].seconds, len(described), len(names))
    return described[name], described[name].seconds

  results, pose = [], np.eye(4)
  for source_name, target_name in pairs:
    try:
      (source, s_seconds), (target, t_seconds) = get(source_name), get(target_name)
      result = _align(source, target, preset=describer.preset, seed=seed, icp=icp,
                      ransac_iterations=ransac_iterations)
      result.timings.update(describe_source=s_seconds, describe_target=t_seconds)
      error = None
    except RegistrationError as e:
      result, error = None, str(e)
    if sequence:
      pose = None if result is None or pose is None else pose @ result.transform
    results.append(PairResult(source_name, target_name, result, error,
                              None if not sequence or pose is None else pose.copy()))
    if result is not None:
      logger.info("%s -> %s: %s", source_name, target_name, result.verdict.line())
    else:
      logger.warning("%s -> %s: failed: %s", source_name, target_name, error)
  logger.info("%d pairs from %d clouds, each described once.", len(pairs), len(described))
  return results
