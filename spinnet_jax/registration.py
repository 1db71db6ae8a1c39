"""Rigid registration from descriptor matches: RANSAC, ICP refinement, and the FPFH baseline.

This is the one module that touches open3d's registration pipelines. Every open3d call passes
its arguments by keyword, because the positional signatures changed between open3d releases
(RANSACConvergenceCriteria lost `max_validation` for `confidence`, for one). Transforms follow the
project convention: the result maps the source into the target frame, x_tgt = T x_src.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Optional

import numpy as np
import open3d as o3d

from spinnet_jax import metrics
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

_reg = o3d.pipelines.registration


@dataclasses.dataclass(frozen=True)
class RegistrationResult:
  """An estimated rigid transform and how well it explains the data.

  Attributes:
    transform: (4, 4), source into target frame.
    fitness: share of source points (RANSAC: source keypoints) whose nearest target point
      (keypoint) lies within the threshold after the transform (open3d's definition).
    inlier_rmse: RMS distance of those inliers, in the clouds' units.
    num_correspondences: correspondences RANSAC was given (0 for ICP).
  """

  transform: np.ndarray
  fitness: float
  inlier_rmse: float
  num_correspondences: int = 0


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
  return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def ransac_on_correspondences(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                              matches: np.ndarray, *, distance_threshold: float,
                              max_iterations: int = 50_000, confidence: float = 0.999,
                              edge_length_similarity: float = 0.9, ransac_n: int = 3,
                              checkers: bool = True, seed: Optional[int] = 0
                              ) -> RegistrationResult:
  """Estimates the transform from putative matches with open3d's RANSAC.

  Args:
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    matches: (M, 2) rows (source index, target index), e.g. mutual nearest neighbours.
    distance_threshold: inlier distance for RANSAC, in the clouds' units (0.05 m for 3DMatch).
    max_iterations: RANSAC iterations (SPEC.md: up to 50,000).
    confidence: stop early at this confidence (1.0 never stops early).
    edge_length_similarity: prune samples whose edge lengths disagree by more than this ratio.
    ransac_n: correspondences per sample.
    checkers: prune samples with the edge-length and distance checkers (the published 3DMatch
      script uses none).
    seed: open3d's global random seed for reproducible runs (None leaves it alone).

  Returns:
    A RegistrationResult; the identity with fitness 0 when there are fewer than `ransac_n`
    matches.
  """
  matches = np.asarray(matches, dtype=np.int32).reshape(-1, 2)
  if len(matches) < max(3, ransac_n):
    logger.warning("RANSAC needs at least %d matches, got %d: returning the identity.",
                    max(3, ransac_n), len(matches))
    return RegistrationResult(np.eye(4), 0.0, 0.0, len(matches))
  if seed is not None:
    o3d.utility.random.seed(int(seed))
  result = _reg.registration_ransac_based_on_correspondence(
      source=_cloud(source_keypoints), target=_cloud(target_keypoints),
      corres=o3d.utility.Vector2iVector(matches),
      **_ransac_settings(distance_threshold, ransac_n, max_iterations, confidence,
                         edge_length_similarity, checkers))
  return _result(result, len(matches))


def ransac_on_features(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                       source_descriptors: np.ndarray, target_descriptors: np.ndarray, *,
                       distance_threshold: float, ransac_n: int = 4,
                       max_iterations: int = 50_000, confidence: float = 1.0,
                       edge_length_similarity: float = 0.9, checkers: bool = True,
                       seed: Optional[int] = 0) -> RegistrationResult:
  """open3d's feature-matching RANSAC, as the published KITTI and ETH scripts register.

  Every source keypoint is paired with its nearest target descriptor (no mutual filter), and
  RANSAC samples `ransac_n` of those pairs. The defaults are the KITTI script's (4-point samples,
  edge-length 0.9 and distance checkers, 50,000 iterations; see `spinnet_jax.protocols` for how
  its `RANSACConvergenceCriteria(50000, 1000)` maps onto today's open3d).

  Args:
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    source_descriptors: (Ks, D).
    target_descriptors: (Kt, D).
    distance_threshold: RANSAC inlier distance (0.3 m in the KITTI script, 0.05 m for ETH).
    ransac_n: correspondences per sample.
    max_iterations: RANSAC iterations.
    confidence: early-stop confidence (1.0 never stops early).
    edge_length_similarity: the edge-length checker's ratio.
    checkers: use the edge-length and distance checkers.
    seed: open3d's global random seed (None leaves it alone).

  Returns:
    A RegistrationResult (num_correspondences: the source keypoints).
  """
  source_descriptors = np.asarray(source_descriptors, np.float64)
  target_descriptors = np.asarray(target_descriptors, np.float64)
  if source_descriptors.ndim != 2 or target_descriptors.ndim != 2 or \
      source_descriptors.shape[1] != target_descriptors.shape[1] or \
      len(source_descriptors) != len(source_keypoints) or \
      len(target_descriptors) != len(target_keypoints):
    raise InputError(f"Descriptors must be (K, D) rows of their keypoints with one D; got "
                     f"{source_descriptors.shape} for {len(source_keypoints)} and "
                     f"{target_descriptors.shape} for {len(target_keypoints)} keypoints.")
  if min(len(source_keypoints), len(target_keypoints)) < ransac_n:
    logger.warning("Feature-matching RANSAC needs at least %d keypoints per side, got %d and "
                    "%d: returning the identity.", ransac_n, len(source_keypoints),
                    len(target_keypoints))
    return RegistrationResult(np.eye(4), 0.0, 0.0, 0)
  if seed is not None:
    o3d.utility.random.seed(int(seed))
  features = []
  for descriptors in (source_descriptors, target_descriptors):
    feature = _reg.Feature()
    feature.data = np.ascontiguousarray(descriptors.T)
    features.append(feature)
  result = _reg.registration_ransac_based_on_feature_matching(
      source=_cloud(source_keypoints), target=_cloud(target_keypoints),
      source_feature=features[0], target_feature=features[1], mutual_filter=False,
      **_ransac_settings(distance_threshold, ransac_n, max_iterations, confidence,
                         edge_length_similarity, checkers))
  return _result(result, len(source_keypoints))


def _ransac_settings(distance_threshold: float, ransac_n: int, max_iterations: int,
                     confidence: float, edge_length_similarity: float, checkers: bool) -> dict:
  """The keyword arguments open3d's two RANSAC entry points share (rigid, no scaling)."""
  checker_list = [_reg.CorrespondenceCheckerBasedOnEdgeLength(
                      similarity_threshold=float(edge_length_similarity)),
                  _reg.CorrespondenceCheckerBasedOnDistance(
                      distance_threshold=float(distance_threshold))] if checkers else []
  return dict(max_correspondence_distance=float(distance_threshold),
              estimation_method=_reg.TransformationEstimationPointToPoint(with_scaling=False),
              ransac_n=int(ransac_n), checkers=checker_list,
              criteria=_reg.RANSACConvergenceCriteria(max_iteration=int(max_iterations),
                                                      confidence=float(confidence)))


def _result(result, num_correspondences: int) -> RegistrationResult:
  return RegistrationResult(np.asarray(result.transformation).copy(), float(result.fitness),
                            float(result.inlier_rmse), num_correspondences)


def refine_with_icp(source_points: np.ndarray, target_points: np.ndarray,
                    initial_transform: np.ndarray, *, distance_threshold: float,
                    max_iterations: int = 50, point_to_plane: bool = False) -> RegistrationResult:
  """Refines a transform with ICP (point-to-point, or point-to-plane with estimated normals)."""
  source, target = _cloud(source_points), _cloud(target_points)
  if point_to_plane:
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=3 * distance_threshold, max_nn=30)
    target.estimate_normals(search_param=search)
    method = _reg.TransformationEstimationPointToPlane()
  else:
    method = _reg.TransformationEstimationPointToPoint(with_scaling=False)
  result = _reg.registration_icp(
      source=source, target=target, max_correspondence_distance=float(distance_threshold),
      init=np.asarray(initial_transform, dtype=np.float64), estimation_method=method,
      criteria=_reg.ICPConvergenceCriteria(max_iteration=int(max_iterations)))
  return RegistrationResult(np.asarray(result.transformation).copy(), float(result.fitness),
                            float(result.inlier_rmse))


def evaluate_alignment(source_points: np.ndarray, target_points: np.ndarray, transform: np.ndarray,
                       *, distance_threshold: float) -> RegistrationResult:
  """Fitness and inlier RMSE of `transform` on whole clouds (open3d's nearest-neighbour check)."""
  result = _reg.evaluate_registration(
      source=_cloud(source_points), target=_cloud(target_points),
      max_correspondence_distance=float(distance_threshold),
      transformation=np.asarray(transform, dtype=np.float64))
  return RegistrationResult(np.asarray(transform, dtype=np.float64), float(result.fitness),
                            float(result.inlier_rmse))


def fpfh_descriptors(points: np.ndarray, keypoints: np.ndarray, *, support_radius: float,
                     normal_radius: Optional[float] = None, max_neighbours: int = 100,
                     sensor_origin: Optional[np.ndarray] = np.zeros(3)) -> np.ndarray:
  """FPFH (Rusu et al. 2009, open3d) descriptors of keypoints in a cloud: the classic baseline.

  Normals come from the cloud and are oriented towards the sensor at the frame's origin, the
  same cue SpinNet's reference axis uses, so the two descriptors see the same information.

  Args:
    points: (N, 3) cloud.
    keypoints: (K, 3) keypoints; each is described at its nearest cloud point.
    support_radius: FPFH's neighbourhood radius (the preset's SpinNet radius, 0.30 m indoors).
    normal_radius: radius of the normal estimate (default support_radius / 3).
    max_neighbours: neighbours kept in each search.
    sensor_origin: where normals point towards; None orients them with a spanning tree instead.

  Returns:
    (K, 33) float32 histograms, L2-normalised (zero rows stay zero).
  """
  keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)
  if len(keypoints) == 0:
    return np.zeros((0, 33), np.float32)
  cloud = _cloud(points)
  normal_radius = support_radius / 3.0 if normal_radius is None else normal_radius
  cloud.estimate_normals(
      search_param=o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
  if sensor_origin is not None:
    cloud.orient_normals_towards_camera_location(camera_location=np.asarray(sensor_origin, float))
  else:
    cloud.orient_normals_consistent_tangent_plane(k=15)
  tree = o3d.geometry.KDTreeFlann(cloud)
  indices = [tree.search_knn_vector_3d(query=k, knn=1)[1][0] for k in keypoints]
  feature = _reg.compute_fpfh_feature(
      input=cloud,
      search_param=o3d.geometry.KDTreeSearchParamHybrid(radius=support_radius,
                                                        max_nn=max_neighbours),
      indices=indices)
  histograms = np.asarray(feature.data).T.astype(np.float32)
  if histograms.shape[0] != len(keypoints):  # open3d releases without `indices` describe all
    histograms = histograms[indices]
  norms = np.linalg.norm(histograms, axis=1, keepdims=True)
  return histograms / np.maximum(norms, 1e-12)


def register_descriptors(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                         source_descriptors: np.ndarray, target_descriptors: np.ndarray, *,
                         distance_threshold: float, max_iterations: int = 50_000,
                         seed: Optional[int] = 0) -> tuple[RegistrationResult, np.ndarray]:
  """Mutual nearest-neighbour matching followed by RANSAC; returns (result, matches)."""
  matches = metrics.mutual_nearest_neighbours(source_descriptors, target_descriptors)
  result = ransac_on_correspondences(source_keypoints, target_keypoints, matches,
                                     distance_threshold=distance_threshold,
                                     max_iterations=max_iterations, seed=seed)
  return result, matches


class RegistrationError(RuntimeError):
  """`register` found no transform: too few matches, or no RANSAC consensus among them."""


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
  """

  transform: np.ndarray
  fitness: float
  inlier_rmse: float
  num_matches: int
  ransac_transform: np.ndarray
  ransac_fitness: float
  source_keypoints: np.ndarray
  target_keypoints: np.ndarray


def _register_keypoints(keypoints, source: np.ndarray, target: np.ndarray,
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
    spec = keypoints if isinstance(keypoints, keypoints_lib.KeypointSpec) else \
        keypoints_lib.parse_spec(text)
    if spec.method == "file":
      raise InputError(f"keypoints {text!r}: one file cannot hold the keypoints of two clouds; "
                       "give 'SOURCE_FILE,TARGET_FILE' or a method such as 'random:1000'.")
    return spec.sample(source, seed=seed), spec.sample(target, seed=seed + 1)
  try:
    kp_source, kp_target = keypoints
  except (TypeError, ValueError):
    raise InputError("keypoints must be a spec string ('random:1000', 'voxel:0.05:1000', "
                     "'fps:1000') or a pair (source_keypoints, target_keypoints) of (K, 3) "
                     "arrays.") from None
  return np.asarray(kp_source, np.float64), np.asarray(kp_target, np.float64)


def _register_sensors(sensor) -> tuple[np.ndarray, np.ndarray]:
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


def register(source: np.ndarray, target: np.ndarray, *, model="3dmatch", keypoints="random:1000",
             sensor=None, seed: int = 0, icp: bool = True, preset=None,
             ransac_iterations: int = 50_000, batch_size: Optional[int] = None,
             precision: str = "float32") -> Registration:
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
    icp: refine RANSAC's estimate with point-to-point ICP on the voxel-downsampled clouds.
    preset: geometry override; default the model's own preset.
    ransac_iterations: RANSAC iteration budget.
    batch_size: patches per describe call (default: the device's).
    precision: the network's arithmetic, "float32" (default, parity with the published model)
      or "bfloat16" (opt-in, for GPUs; see `spinnet_jax.describe`).

  Returns:
    A `Registration` with the transform and its fit figures.

  Raises:
    RegistrationError: fewer than 3 mutual matches, or RANSAC found no consensus; the message
      says what to try.
  """
  import spinnet_jax  # pylint: disable=g-import-not-at-top  (the core imports JAX)
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax import network  # pylint: disable=g-import-not-at-top
  network.check_precision(precision)  # before the keypoints are drawn, not after
  loaded = spinnet_jax.load_pretrained(model, preset=preset)
  radius = loaded.preset.support_radius
  voxel = radius / 12  # 2.5 cm for the 3DMatch radius: the density the weights were trained at
  source, target = np.asarray(source), np.asarray(target)
  kp_source, kp_target = _register_keypoints(keypoints, source, target, seed)
  sensor_source, sensor_target = _register_sensors(sensor)
  descriptors = [np.asarray(spinnet_jax.describe(cloud, kp, model=loaded, seed=s, sensor=at,
                                                 batch_size=batch_size, precision=precision))
                 for cloud, kp, s, at in ((source, kp_source, seed, sensor_source),
                                          (target, kp_target, seed + 1, sensor_target))]
  matches = metrics.mutual_nearest_neighbours(*descriptors)
  advice = (f" Check that the clouds overlap and are in metres (support radius {radius:g} m), "
            "give each cloud's sensor position if it is not at the origin, or try more keypoints "
            "(e.g. keypoints='random:5000').")
  if len(matches) < 3:
    raise RegistrationError(f"Registration needs at least 3 mutual descriptor matches, found "
                            f"{len(matches)} among {len(kp_source)} and {len(kp_target)} "
                            f"keypoints.{advice}")
  ransac = ransac_on_correspondences(kp_source, kp_target, matches,
                                     distance_threshold=radius / 6,
                                     max_iterations=ransac_iterations, seed=seed)
  if ransac.fitness <= 0:
    raise RegistrationError(f"RANSAC found no consensus among {len(matches)} mutual matches."
                            f"{advice}")
  logging.getLogger(__name__).info("%d mutual matches; RANSAC fitness %.3f.", len(matches),
                                   ransac.fitness)
  down = [keypoints_lib.sample_keypoints(cloud, len(cloud), "voxel", voxel_size=voxel)
          for cloud in (source, target)]
  transform = ransac.transform
  if icp:
    transform = refine_with_icp(*down, transform, distance_threshold=2 * voxel).transform
  check = evaluate_alignment(*down, transform, distance_threshold=2 * voxel)
  return Registration(transform, check.fitness, check.inlier_rmse, len(matches),
                      ransac.transform, ransac.fitness, kp_source, kp_target)
