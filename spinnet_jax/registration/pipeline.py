"""Registration end to end: describe each cloud once, match, estimate, ICP, and a verdict.

`register(source, target)` aligns one pair (SC2-PCR by default, or RANSAC);
`register_many(clouds, pairs)` aligns many pairs (or
a sequence, each scan onto the previous one, with the chained poses) and describes every cloud
once, however many pairs it is in, optionally through the on-disk descriptor cache that
`evaluate.py` uses. Every result carries a `spinnet_jax.registration.verdict.Verdict`: the
calibrated probability that the transform is within the benchmark's success thresholds. The geometry
(RANSAC, ICP, FPFH, errors) lives in `spinnet_jax.registration.alignment`; this module sits above it
and above the descriptor API.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Optional, Sequence

import numpy as np

from spinnet_jax.registration import clouds as clouds_lib
from spinnet_jax.registration import estimation, frame as frame_lib, metrics
from spinnet_jax.registration import free_space as free_space_lib
from spinnet_jax.registration import refinement
from spinnet_jax.registration import verdict as verdict_lib
# Part of what register_many's callers see (PairResult holds DescribedClouds).
from spinnet_jax.registration.clouds import DescribedCloud, cloud_seed  # noqa: F401
# The one registration result type; `register` returns one with every field filled in.
from spinnet_jax.registration.result import Registration
from spinnet_jax.errors import InputError, RegistrationError

logger = logging.getLogger(__name__)
ICP_METHODS = ("point_to_point", "point_to_plane")
ESTIMATORS = estimation.ESTIMATORS
DEFAULT_KEYPOINTS = "random:1000"  # register's, register_many's and spinnet-describe's default


def _icp_method(icp) -> Optional[str]:
  if icp is True:
    return "point_to_point"
  if icp is False or icp is None:
    return None
  if icp not in ICP_METHODS:
    raise InputError(f"icp={icp!r}: give True, False, or one of {', '.join(ICP_METHODS)}.")
  return icp


def _align(source: DescribedCloud, target: DescribedCloud, *, preset, seed: int, icp,
           ransac_iterations: int, estimator: str = "sc2", sensors=(None, None),
           free_space: bool = True) -> Registration:
  """Matches two described clouds, estimates the transform, refines it by ICP, and judges it.

  With `free_space` False the verdict does not read the free-space share (its first stage
  alone judges): for clouds that are not in their sensors' frames.

  Everything after describing runs on clouds centred on their downsampled points' mean, in
  float64 (`frame.centred_frame`), and the transforms go back to the clouds' own frames at the
  end: a pair far from its origin (UTM coordinates) registers and is judged as at the origin.
  """
  radius = preset.support_radius
  voxel = radius / 12
  timings = {}
  start = time.perf_counter()
  matches = metrics.mutual_nearest_neighbours(source.descriptors, target.descriptors)
  timings["match"] = time.perf_counter() - start
  advice = (f" Check that the clouds overlap and are in metres (support radius {radius:g} m; "
            "--scale 0.001 for clouds in millimetres), give each cloud's sensor position if it is "
            "not at the origin, or try more keypoints (e.g. keypoints='random:5000').")
  if estimator == "ransac" and len(matches) < 3:
    raise RegistrationError(f"RANSAC needs at least 3 mutual descriptor matches, found "
                            f"{len(matches)} among {len(source.keypoints)} and "
                            f"{len(target.keypoints)} keypoints.{advice}")
  frame = frame_lib.centred_frame(source.down, target.down, source.keypoints, target.keypoints)
  start = time.perf_counter()
  try:
    found = estimation.estimate(
        estimator, frame.source_keypoints, frame.target_keypoints, source.descriptors,
        target.descriptors, matches, distance=radius / 6, seed=seed,
        rules=dataclasses.replace(estimation.ransac.CURRENT, max_iteration=ransac_iterations))
  except RegistrationError as e:
    raise RegistrationError(f"{e}{advice}") from None
  timings["estimate"] = time.perf_counter() - start
  estimate = found.transform
  start = time.perf_counter()
  method = _icp_method(icp)
  transform = refinement.refine_in_frame(frame, estimate, preset, method)
  timings["icp"] = time.perf_counter() - start
  start = time.perf_counter()
  # The verdict reads the point-to-point refinement it was fitted on, whatever was returned.
  fitted_on = (transform if method == "point_to_point" else
               refinement.refine_in_frame(frame, estimate, preset, "point_to_point"))
  about = (verdict_lib.ABOUT_RETURNED if method == "point_to_point" else
           "the point-to-point ICP refinement of the estimate, not the returned "
           + ("unrefined estimate" if method is None else "point-to-plane refinement"))
  judged = verdict_lib.judge_in_frame(
      frame, matches, estimate, fitted_on, preset, search=found.search, estimator=estimator,
      about=about, free_space_share=(free_space_lib.share_in_frame(frame, fitted_on, sensors,
                                                                   radius)
                                     if free_space else None))
  figures = judged.figures
  timings["verdict"] = time.perf_counter() - start
  logger.info("%d mutual matches; %s: %.3f of the keypoints fit.", len(matches), estimator,
              figures["keypoint_fitness"])
  fitness, rmse = figures["fitness"], figures["inlier_rmse_voxels"] * voxel
  if method != "point_to_point":  # the returned transform's own fit, not the verdict's
    from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top
    check = alignment.evaluate_alignment(frame.source_down, frame.target_down, transform,
                                         distance_threshold=2 * voxel)
    fitness, rmse = check.fitness, check.inlier_rmse
  return Registration(frame.to_user(transform), fitness, rmse, len(matches),
                      frame.to_user(estimate), figures["keypoint_fitness"], source.keypoints,
                      target.keypoints, judged, matches, timings, estimator, found.search)


def register(source: np.ndarray, target: np.ndarray, *, model="3dmatch", keypoints=None,
             sensor=None, seed: int = 0, icp=True, preset=None,
             ransac_iterations: int = 50_000, batch_size: Optional[int] = None,
             precision: str = "float32", cache_dir=None, estimator: str = "sc2",
             descriptors=None, free_space: bool = True) -> Registration:
  """Aligns `source` onto `target` with SpinNet descriptors, an estimator and (optionally) ICP.

  Args:
    source: (N, 3) cloud to move, in metres for the published presets.
    target: (M, 3) cloud that stays.
    model: preset name, weights/checkpoint path or loaded model (see `spinnet_jax.describe`).
    keypoints: a spec ("random:1000", the default, "voxel:0.05:1000", "fps:1000"; see
      `spinnet_jax.sample_keypoints`), "adaptive:START:CAP[:STOP]" (random keypoints in rounds:
      START a cloud, doubled, describing only the new ones, until the verdict's probability
      reaches STOP, default `keypoints.ADAPTIVE_STOP` = 0.97, or CAP is reached;
      `keypoint_rounds` and `patches_described` say what it took),
      "SOURCE_FILE,TARGET_FILE" (indices or coordinates), or a pair of (K, 3) arrays. With
      `descriptors`, a spec takes the first rows of the files (default: every stored keypoint).
    sensor: each cloud's sensor position in its own frame (None: the origin); one (x, y, z) for
      both, or a pair. Scans far from their frame's origin need it (see `describe`).
    seed: seeds keypoints, patches and RANSAC; each cloud draws with a seed made of this one and
      its own points (`cloud_seed`), so a cloud gets the same keypoints in `register_many`.
    icp: refine the estimate on the voxel-downsampled clouds: True or "point_to_point",
      "point_to_plane" (normals estimated from the target), or False.
    preset: geometry override; default the model's own preset.
    ransac_iterations: RANSAC iteration budget (estimator "ransac").
    batch_size: patches per describe call (default: the device's).
    precision: the network's arithmetic, "float32" (default, parity with the published model)
      or "bfloat16" (opt-in, for GPUs; see `spinnet_jax.describe`).
    cache_dir: a descriptor cache folder (as `evaluate.py --cache_dir`); None describes anew.
    estimator: "sc2" (default: second-order spatial compatibility, `spinnet_jax.registration.sc2`,
    on the
      nearest descriptors both ways) or "ransac" (`spinnet_jax.registration.ransac.CURRENT` on
      the mutual matches); docs/evaluation.md compares them.
    descriptors: (source file, target file) written by `spinnet_jax.describe_files` /
      `spinnet-describe` with this model: their keypoints and descriptors are used instead of
      describing (`sensor` is then not used). Both routes draw with the same seed, so the files
      of `describe_files(..., keypoints=K, seed=S)` register as `register(..., keypoints=K,
      seed=S)` does.
    free_space: let the verdict read where the refined transform puts each cloud's points in
      the space the other's sensor sees through (`free_space_share`, measured from `sensor`).
      False for clouds not in their sensors' frames (merged or georeferenced tiles, scans moved
      after capture): the verdict's first stage alone judges then (docs/registration.md gives
      its held-out figures).

  Returns:
    A `Registration` with the transform, its fit figures and its `verdict`.

  Raises:
    RegistrationError: fewer than 3 mutual matches, or the estimator found no consensus; the
      message says what to try.
  """
  _icp_method(icp)
  estimation.check_estimator(estimator)
  source, target = np.asarray(source), np.asarray(target)
  sensor_source, sensor_target = clouds_lib.sensors(sensor)
  if descriptors is None and clouds_lib.keypoint_order(
      DEFAULT_KEYPOINTS if keypoints is None else keypoints) is not None:
    # A sampling spec (adaptive ones included): the clouds' own keypoints, as register_many draws.
    pair = CloudSet({"source": source, "target": target}, model=model, keypoints=keypoints,
                    sensors={"source": sensor_source, "target": sensor_target}, seed=seed,
                    preset=preset, batch_size=batch_size, precision=precision,
                    cache_dir=cache_dir)
    return pair.align("source", "target", icp=icp, ransac_iterations=ransac_iterations,
                      estimator=estimator, free_space=free_space)
  describer = clouds_lib.Describer(model, preset=preset, batch_size=batch_size, precision=precision,
                         cache_dir=cache_dir)
  if descriptors is not None:
    if isinstance(descriptors, dict):
      descriptors = tuple(descriptors.values())
    if len(descriptors) != 2:
      raise InputError("descriptors: give (source file, target file).")
    described = [describer.stored(source, descriptors[0], keypoints, seed),
                 describer.stored(target, descriptors[1], keypoints, seed)]
  else:
    keypoints = DEFAULT_KEYPOINTS if keypoints is None else keypoints
    kp_source, kp_target = clouds_lib.keypoint_pair(keypoints, source, target, seed)
    order = clouds_lib.keypoint_order(keypoints)
    described = [describer(source, kp_source, cloud_seed(seed, source), sensor_source, order),
                 describer(target, kp_target, cloud_seed(seed, target), sensor_target, order)]
  result = _align(*described, preset=describer.preset, seed=seed, icp=icp,
                  ransac_iterations=ransac_iterations, estimator=estimator,
                  sensors=(sensor_source, sensor_target), free_space=free_space)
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
                  model="3dmatch", keypoints=None, sensors=None, seed: int = 0,
                  icp=True, preset=None, ransac_iterations: int = 50_000,
                  batch_size: Optional[int] = None, precision: str = "float32",
                  cache_dir=None, estimator: str = "sc2",
                  descriptors: Optional[dict] = None,
                  free_space: bool = True) -> list[PairResult]:
  """Registers many pairs of clouds, describing every cloud once.

  Args:
    clouds: {name: (N, 3) array or file path}, or a list of arrays or paths (named by their
      position, or by the path). Files are read with `spinnet_jax.io.read_point_cloud` when first
      needed.
    pairs: (source name, target name) pairs (list positions for a list); with `sequence`, leave
      it out: each cloud is registered onto the one before it.
    sequence: register clouds[i] onto clouds[i - 1] and chain the poses into the first cloud's
      frame (`PairResult.pose`).
    model, keypoints, seed, icp, preset, ransac_iterations, batch_size, precision, cache_dir,
      estimator, free_space: as for `register` (a keypoint spec only). A cloud draws its
      keypoints and patches from the seed and its own points (`cloud_seed`), so a pair gives
      what a lone `register` call gives, wherever its clouds stand in the list.
    sensors: {name: (x, y, z)} sensor positions (default the origin).
    descriptors: {name: file written by `spinnet-describe`}: those clouds' stored keypoints and
      descriptors are used instead of describing them.

  Returns:
    One `PairResult` per pair, in order; a pair that fails carries its error instead of
    stopping the others.
  """
  named = named_clouds(clouds)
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
  _icp_method(icp)
  estimation.check_estimator(estimator)
  described = CloudSet(named, model=model, keypoints=keypoints, sensors=sensors, seed=seed,
                       preset=preset, batch_size=batch_size, precision=precision,
                       cache_dir=cache_dir, descriptors=descriptors)
  results, pose = [], np.eye(4)
  for source_name, target_name in pairs:
    try:
      result = described.align(source_name, target_name, icp=icp,
                               ransac_iterations=ransac_iterations, estimator=estimator,
                               free_space=free_space)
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
  logger.info("%d pairs from %d clouds, each described once (%d patches).", len(pairs),
              len(described._points), described.describer.patches_described)
  return results


def named_clouds(clouds) -> dict:
  """{name: cloud} from a dict, or a list named by its paths (or positions, for arrays)."""
  return dict(clouds) if isinstance(clouds, dict) else {
      (str(c) if isinstance(c, (str, bytes)) or hasattr(c, "__fspath__") else str(n)): c
      for n, c in enumerate(clouds)}


class CloudSet:
  """Clouds by name, each read and described once, when first asked for (`get`).

  The describing of `register_many` and `spinnet_jax.reconstruct`: keypoints from `keypoints`
  (a spec, default random:1000) with each cloud's own seed, through the descriptor cache with
  `cache_dir`, or from `descriptors` ({name: spinnet-describe file}).
  """

  def __init__(self, named: dict, *, model="3dmatch", keypoints=None, sensors=None, seed=0,
               preset=None, batch_size=None, precision="float32", cache_dir=None,
               descriptors=None):
    self.named, self.keypoints, self.sensors, self.seed = named, keypoints, sensors, seed
    self.descriptors = descriptors
    self.spec = clouds_lib.keypoint_spec(DEFAULT_KEYPOINTS if keypoints is None else keypoints)
    self.describer = clouds_lib.Describer(model, preset=preset, batch_size=batch_size,
                                          precision=precision, cache_dir=cache_dir)
    self.done: dict[tuple[str, int], DescribedCloud] = {}
    self._points: dict[str, np.ndarray] = {}
    self._keypoints: dict[str, np.ndarray] = {}

  def points(self, name: str) -> np.ndarray:
    from spinnet_jax.storage import io  # pylint: disable=g-import-not-at-top
    if name not in self._points:
      cloud = self.named[name]
      self._points[name] = np.asarray(io.read_point_cloud(cloud) if isinstance(
          cloud, (str, bytes)) or hasattr(cloud, "__fspath__") else cloud)
    return self._points[name]

  def sensor(self, name: str) -> np.ndarray:
    """The cloud's sensor position in its own frame (the origin unless `sensors` names it)."""
    return (np.zeros(3) if not self.sensors or name not in self.sensors else
            np.asarray(self.sensors[name], np.float64))

  def get(self, name: str, count: Optional[int] = None) -> tuple[DescribedCloud, float]:
    """(the cloud described at `count` keypoints (default the spec's; an adaptive spec's first
    round), seconds spent now: 0 when it held them)."""
    count = self.spec.rounds[0] if count is None else count
    if (name, count) in self.done:
      return self.done[name, count], 0.0
    points = self.points(name)
    if self.descriptors and name in self.descriptors:
      self.done[name, count] = self.describer.stored(points, self.descriptors[name],
                                                     self.keypoints, self.seed)
      return self.done[name, count], self.done[name, count].seconds
    seed_of_cloud = cloud_seed(self.seed, points)
    if name not in self._keypoints:
      self._keypoints[name] = self.spec.sample(points, seed=seed_of_cloud)
    self.done[name, count] = self.describer(points, self._keypoints[name][:count],
                                            seed_of_cloud, self.sensor(name), self.spec.order)
    described = self.done[name, count]
    logger.info("Described %s: %d keypoints, %s in %.1f s.", name, len(described.keypoints),
                "from the cache" if described.cached else "computed", described.seconds)
    return described, described.seconds

  def align(self, source: str, target: str, **options) -> Registration:
    """Registers two of the clouds: once at the spec's count or, for an adaptive spec, in rounds
    of doubling keypoints until the verdict's probability reaches the spec's stop (default
    `keypoints.ADAPTIVE_STOP`) or the cap.

    Each round describes only the keypoints the clouds do not hold yet (nested keypoints, the
    describer's cache). The result's `keypoint_rounds` lists the counts tried and
    `patches_described` the patches a registration of this pair alone describes (both clouds at
    the last round's count).

    Raises:
      RegistrationError: the last round found no transform.
    """
    rounds, tried, failure = self.spec.rounds, [], None
    for count in rounds:
      tried.append(count)
      (s, s_seconds), (t, t_seconds) = self.get(source, count), self.get(target, count)
      try:
        result = _align(s, t, preset=self.describer.preset, seed=self.seed,
                        sensors=(self.sensor(source), self.sensor(target)), **options)
      except RegistrationError as e:
        result, failure = None, e
      if result is not None:
        result.timings.update(describe_source=s_seconds, describe_target=t_seconds)
        if result.verdict.probability >= self.spec.stop or count == rounds[-1]:
          return dataclasses.replace(result, keypoint_rounds=tuple(tried),
                                     patches_described=len(s.keypoints) + len(t.keypoints))
    raise failure
