"""Rigid registration geometry: RANSAC, ICP refinement, alignment checks, the FPFH baseline.

RANSAC is the project's own (`spinnet_jax.registration.ransac`, JAX), so results do not depend on
the installed open3d's loop or its global random generator; ICP, alignment checks and FPFH are
open3d's. This is the one module that touches open3d's registration pipelines; every open3d call
passes its arguments by keyword, because the positional signatures changed between open3d
releases. Transforms follow the project convention: the result maps the source into the target
frame, x_tgt = T x_src; every function returns the one result type, `result.Registration`. The
end-to-end `register` (describe, match, estimate, ICP, verdict) is
`spinnet_jax.registration.pipeline`'s.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Optional

import numpy as np
import open3d as o3d

from spinnet_jax.registration import metrics
from spinnet_jax.registration import ransac as ransac_lib
from spinnet_jax.errors import InputError
from spinnet_jax.registration.result import Registration

logger = logging.getLogger(__name__)

_reg = o3d.pipelines.registration


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
  return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def ransac_on_correspondences(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                              matches: np.ndarray, *, distance_threshold: float,
                              max_iterations: int = 50_000, confidence: float = 0.999,
                              edge_length_similarity: float = 0.9, ransac_n: int = 3,
                              checkers: bool = True, seed: int = 0,
                              rules: Optional[ransac_lib.RansacRules] = None
                              ) -> Registration:
  """Estimates the transform from putative matches by RANSAC (`spinnet_jax.registration.ransac`, in
  JAX).

  The loop is today's open3d correspondence RANSAC (`ransac.CURRENT`: checkers after the fit,
  scoring by the share of source keypoints with a target keypoint within the distance, early
  exit at `confidence`) unless `rules` names another, e.g. `ransac.PUBLISHED_CORRESPONDENCE`.

  Args:
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    matches: (M, 2) rows (source index, target index), e.g. mutual nearest neighbours.
    distance_threshold: inlier distance for RANSAC, in the clouds' units (0.05 m for 3DMatch).
    max_iterations: RANSAC samples at most (docs/model.md section 5: up to 50,000).
    confidence: exit early at this confidence (1.0 never exits early).
    edge_length_similarity: prune samples whose edge lengths disagree by more than this ratio.
    ransac_n: correspondences per sample.
    checkers: prune samples with the edge-length and distance checkers.
    seed: seeds this RANSAC's own samples (a jax.random key); nothing global is touched.
    rules: the whole loop instead of the four settings above.

  Returns:
    A `Registration` (see `ransac.ransac`); the identity with fitness 0 when there are fewer
    than `ransac_n` matches.
  """
  matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
  metrics.check_finite("RANSAC", source_keypoints=source_keypoints,
                       target_keypoints=target_keypoints)
  if len(matches) < max(3, ransac_n):
    logger.warning("RANSAC needs at least %d matches, got %d: returning the identity.",
                    max(3, ransac_n), len(matches))
    return Registration(np.eye(4), num_matches=len(matches), estimator="ransac")
  if rules is None:
    rules = ransac_lib.RansacRules(scoring="nearest", checkers=checkers,
                                   edge_length=edge_length_similarity,
                                   max_iteration=max_iterations, confidence=confidence)
  return ransac_lib.ransac(source_keypoints, target_keypoints, matches,
                           distance=distance_threshold, rules=rules, ransac_n=ransac_n, seed=seed)


def ransac_on_features(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                       source_descriptors: np.ndarray, target_descriptors: np.ndarray, *,
                       distance_threshold: float, ransac_n: int = 4,
                       max_iterations: int = 50_000, max_validation: Optional[int] = 1000,
                       edge_length_similarity: float = 0.9, checkers: bool = True,
                       seed: int = 0) -> Registration:
  """Feature-matching RANSAC as open3d 0.10/0.11 ran it for the ETH and KITTI scripts.

  Every source keypoint is paired with its nearest target descriptor (no mutual filter), and
  RANSAC samples `ransac_n` of those pairs, stops after `max_validation` samples passed the
  checkers (or `max_iterations` samples) and scores a hypothesis by the share of source keypoints
  with a target keypoint within the distance (`spinnet_jax.registration.ransac.PUBLISHED_FEATURES`).
  The defaults are the KITTI script's: 4-point samples, edge-length 0.9 and distance checkers,
  `RANSACConvergenceCriteria(50000, 1000)`.

  Args:
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    source_descriptors: (Ks, D).
    target_descriptors: (Kt, D).
    distance_threshold: RANSAC inlier distance (0.3 m in the KITTI script, 0.05 m for ETH).
    ransac_n: correspondences per sample.
    max_iterations: samples at most.
    max_validation: samples passing the checkers after which the loop stops (None: no cap).
    edge_length_similarity: the edge-length checker's ratio.
    checkers: use the edge-length and distance checkers.
    seed: seeds this RANSAC's own samples.

  Returns:
    A `Registration` (num_matches: the source keypoints).
  """
  metrics.check_finite("RANSAC", source_keypoints=source_keypoints,
                       target_keypoints=target_keypoints)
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
    return Registration(np.eye(4), estimator="ransac")
  corres = ransac_lib.nearest_descriptor_correspondences(source_descriptors, target_descriptors)
  rules = ransac_lib.RansacRules(scoring="nearest", checkers=checkers,
                                 edge_length=edge_length_similarity,
                                 max_iteration=max_iterations, max_validation=max_validation)
  result = ransac_on_correspondences(source_keypoints, target_keypoints, corres,
                                     distance_threshold=distance_threshold, ransac_n=ransac_n,
                                     seed=seed, rules=rules)
  return dataclasses.replace(result, num_matches=len(source_keypoints))


def refine_with_icp(source_points: np.ndarray, target_points: np.ndarray,
                    initial_transform: np.ndarray, *, distance_threshold: float,
                    max_iterations: int = 50, point_to_plane: bool = False) -> Registration:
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
  return Registration(np.asarray(result.transformation).copy(), float(result.fitness),
                      float(result.inlier_rmse), estimator="icp")


def evaluate_alignment(source_points: np.ndarray, target_points: np.ndarray, transform: np.ndarray,
                       *, distance_threshold: float) -> Registration:
  """Fitness and inlier RMSE of `transform` on whole clouds (open3d's nearest-neighbour check)."""
  result = _reg.evaluate_registration(
      source=_cloud(source_points), target=_cloud(target_points),
      max_correspondence_distance=float(distance_threshold),
      transformation=np.asarray(transform, dtype=np.float64))
  return Registration(np.asarray(transform, dtype=np.float64), float(result.fitness),
                      float(result.inlier_rmse), estimator="check")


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


def information_matrix(source_down: np.ndarray, target_down: np.ndarray, transform: np.ndarray,
                       max_distance: float) -> np.ndarray:
  """The 6x6 information matrix of a pairwise registration for a pose graph (open3d's
  `get_information_matrix_from_point_clouds`: the correspondences within `max_distance`)."""
  return np.asarray(_reg.get_information_matrix_from_point_clouds(
      source=_cloud(source_down), target=_cloud(target_down),
      max_correspondence_distance=max_distance, transformation=np.asarray(transform, np.float64)))


def optimise_pose_graph(poses: list, edges: list, max_distance: float, *,
                        edge_prune_threshold: float = 0.25,
                        preference_loop_closure: float = 1.0) -> tuple[list, list]:
  """Open3D's global optimisation of a pose graph, every option stated.

  Args:
    poses: a (4, 4) first pose per node, mapping its frame into the world (node 0 is kept fixed:
      the reference node).
    edges: (source node, target node, transform mapping source into target, 6x6 information,
      uncertain) per edge: certain edges are trusted, uncertain ones (loop closures) weighted by
      the line process (Choi et al. 2015) and pruned below `edge_prune_threshold`.
    max_distance: the correspondence distance the line process's residuals are scaled by.

  Returns:
    (the optimised poses, for each edge whether it survived the pruning).
  """
  graph = _reg.PoseGraph()
  for pose in poses:
    graph.nodes.append(_reg.PoseGraphNode(np.asarray(pose, np.float64)))
  for source, target, transform, information, uncertain in edges:
    graph.edges.append(_reg.PoseGraphEdge(source, target, np.asarray(transform, np.float64),
                                          np.asarray(information, np.float64),
                                          uncertain=bool(uncertain)))
  # The criteria have no keyword constructor: every field is set on the default one. The
  # option's keyword and default constructors disagree (0.03 against 0.075 m correspondences),
  # so each of its fields is given.
  criteria = _reg.GlobalOptimizationConvergenceCriteria()
  for name, value in dict(max_iteration=100, min_relative_increment=1e-6,
                          min_relative_residual_increment=1e-6, min_right_term=1e-6,
                          min_residual=1e-6, max_iteration_lm=20, upper_scale_factor=2.0 / 3.0,
                          lower_scale_factor=1.0 / 3.0).items():
    setattr(criteria, name, value)
  option = _reg.GlobalOptimizationOption(
      max_correspondence_distance=max_distance, edge_prune_threshold=edge_prune_threshold,
      preference_loop_closure=preference_loop_closure, reference_node=0)
  _reg.global_optimization(graph, _reg.GlobalOptimizationLevenbergMarquardt(), criteria, option)
  survived = {(e.source_node_id, e.target_node_id) for e in graph.edges}
  return ([np.asarray(n.pose) for n in graph.nodes],
          [(source, target) in survived for source, target, *_ in edges])
