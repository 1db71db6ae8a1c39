"""The benchmark metrics of local-descriptor registration, in one place and in NumPy.

Conventions (docs/model.md section 5): matches are mutual nearest neighbours in descriptor space, as
(source index, target index) rows; the ground truth T maps the source into the target frame. A
match is an inlier when ||T p_src - p_tgt|| < tau_1 (0.10 m); the inlier ratio (IR) is inliers /
matches; feature matching recall (FMR) is the share of pairs with IR > tau_2 (0.05). Registration
recall (RR) counts pairs whose estimated transform has a 3DMatch RMSE below 0.2 m under the pair's
gt.info information matrix; KITTI counts RTE < 2 m and RRE < 5 degrees as a success.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from spinnet_jax.errors import InputError

TAU_1 = 0.10  # metres: inlier distance
TAU_2 = 0.05  # inlier ratio a pair needs to count as matched
RMSE_THRESHOLD = 0.2  # metres: 3DMatch registration success
KITTI_MAX_RTE = 2.0  # metres
KITTI_MAX_RRE = 5.0  # degrees


def nearest_neighbours(queries: np.ndarray, references: np.ndarray,
                       chunk: int = 2048) -> np.ndarray:
  """Index of each query's nearest reference (Euclidean), computed exactly in chunks."""
  queries = np.asarray(queries, dtype=np.float64)
  references = np.asarray(references, dtype=np.float64)
  ref_sq = np.einsum("ij,ij->i", references, references)
  out = np.empty(queries.shape[0], dtype=np.int64)
  for start in range(0, queries.shape[0], chunk):
    q = queries[start:start + chunk]
    # ||q||^2 is constant per row, so it does not change the argmin.
    out[start:start + chunk] = np.argmin(ref_sq[None, :] - 2.0 * q @ references.T, axis=1)
  return out


def nearest_two(queries: np.ndarray, references: np.ndarray,
                chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
  """Each query's nearest reference and the ratio of its distance to the second nearest's.

  Returns (index (Q,) int64, ratio (Q,) float64 in [0, 1]; 1 with a single reference): Lowe's
  ratio test, low where the match is distinctive.
  """
  queries = np.asarray(queries, dtype=np.float64)
  references = np.asarray(references, dtype=np.float64)
  ref_sq = np.einsum("ij,ij->i", references, references)
  index = np.empty(queries.shape[0], dtype=np.int64)
  ratio = np.ones(queries.shape[0], dtype=np.float64)
  for start in range(0, queries.shape[0], chunk):
    q = queries[start:start + chunk]
    # The argmin as `nearest_neighbours` takes it (||q||^2 left out), so the rows agree.
    partial = ref_sq[None, :] - 2.0 * q @ references.T
    index[start:start + chunk] = np.argmin(partial, axis=1)
    d2 = np.maximum(partial + np.einsum("ij,ij->i", q, q)[:, None], 0.0)
    if references.shape[0] > 1:
      two = np.sqrt(np.partition(d2, 1, axis=1)[:, :2])
      ratio[start:start + chunk] = two[:, 0] / np.maximum(two[:, 1], 1e-12)
  return index, ratio


def check_finite(what: str, **arrays) -> None:
  """Raises InputError naming the first array (keyword) with a NaN or infinite row.

  `what` names the caller ("ransac", "register"): a NaN keypoint matches nothing and an
  estimator would return the identity as if the data had no consensus, so it is refused.
  """
  for name, array in arrays.items():
    if array is None:
      continue
    rows = np.asarray(array, np.float64)
    rows = rows.reshape(len(rows), -1) if rows.ndim else rows.reshape(1, 1)
    bad = int(np.sum(~np.isfinite(rows).all(axis=1)))
    if bad:
      raise InputError(f"{what}: {bad} of {len(rows)} {name} rows are not finite (NaN or inf); "
                       "drop those rows (and their descriptors) first.")


def nearest_correspondences(source_descriptors: np.ndarray, target_descriptors: np.ndarray, *,
                            with_ratio: bool = False):
  """Nearest neighbours in descriptor space both ways, as one set of correspondences.

  The rows (i, nearest target of source i) and (nearest source of target j, j), each pair
  once, sorted: SC2-PCR's input. At a few hundred keypoints per cloud the second direction adds
  inliers the first misses (on 3DMatch redkitchen at 250 keypoints, docs/evaluation.md).

  Returns:
    (M, 2) int64 rows (source index, target index), Ks <= M <= Ks + Kt; with `with_ratio`, also
    (M,) the lower of the row's ratio tests (`nearest_two`) in the directions that found it,
    which SC2 reads to keep the most distinctive rows when there are more than it takes.
  """
  source_descriptors = np.asarray(source_descriptors)
  target_descriptors = np.asarray(target_descriptors)
  if len(source_descriptors) == 0 or len(target_descriptors) == 0:
    empty = np.zeros((0, 2), dtype=np.int64)
    return (empty, np.zeros(0)) if with_ratio else empty
  nearest_target, ratio_forward = nearest_two(source_descriptors, target_descriptors)
  nearest_source, ratio_backward = nearest_two(target_descriptors, source_descriptors)
  forward = np.stack([np.arange(len(source_descriptors)), nearest_target], axis=1)
  backward = np.stack([nearest_source, np.arange(len(target_descriptors))], axis=1)
  rows, inverse = np.unique(np.concatenate([forward, backward]), axis=0, return_inverse=True)
  rows = rows.astype(np.int64)
  if not with_ratio:
    return rows
  ratio = np.ones(len(rows))
  np.minimum.at(ratio, inverse.reshape(-1), np.concatenate([ratio_forward, ratio_backward]))
  return rows, ratio


def mutual_nearest_neighbours(source_descriptors: np.ndarray,
                              target_descriptors: np.ndarray) -> np.ndarray:
  """Mutual nearest neighbours in descriptor space.

  Args:
    source_descriptors: (Ks, D).
    target_descriptors: (Kt, D).

  Returns:
    (M, 2) int64 rows (i, j): target j is i's nearest neighbour and source i is j's.
  """
  source_descriptors = np.asarray(source_descriptors)
  target_descriptors = np.asarray(target_descriptors)
  if source_descriptors.ndim != 2 or target_descriptors.ndim != 2 or \
      source_descriptors.shape[1] != target_descriptors.shape[1]:
    raise ValueError(f"Descriptors must be (K, D) with the same D; got "
                     f"{source_descriptors.shape} and {target_descriptors.shape}.")
  if len(source_descriptors) == 0 or len(target_descriptors) == 0:
    return np.zeros((0, 2), dtype=np.int64)
  forward = nearest_neighbours(source_descriptors, target_descriptors)
  backward = nearest_neighbours(target_descriptors, source_descriptors)
  source_idx = np.flatnonzero(backward[forward] == np.arange(len(forward)))
  return np.stack([source_idx, forward[source_idx]], axis=1)


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
  """Applies a (4, 4) rigid transform to (N, 3) points."""
  transform = np.asarray(transform, dtype=np.float64)
  return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def match_residuals(source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                    matches: np.ndarray, transform: np.ndarray) -> np.ndarray:
  """||T p_src - p_tgt|| for every match (the distances the inlier test thresholds)."""
  matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
  moved = transform_points(transform, np.asarray(source_keypoints)[matches[:, 0]])
  return np.linalg.norm(moved - np.asarray(target_keypoints)[matches[:, 1]], axis=1)


def inlier_ratio(residuals: np.ndarray, tau_1: float = TAU_1) -> float:
  """Fraction of matches whose residual is below tau_1 (0 for a pair without matches)."""
  residuals = np.asarray(residuals)
  return float(np.mean(residuals < tau_1)) if residuals.size else 0.0


def feature_matching_recall(inlier_ratios: Sequence[float], tau_2: float = TAU_2) -> float:
  """Share of pairs whose inlier ratio exceeds tau_2."""
  inlier_ratios = np.asarray(inlier_ratios, dtype=np.float64)
  if inlier_ratios.size == 0:
    raise ValueError("feature_matching_recall needs at least one pair.")
  return float(np.mean(inlier_ratios > tau_2))


def mean_inlier_ratio(inlier_ratios: Sequence[float], tau_2: float = TAU_2,
                      pairs: str = "all") -> float:
  """Mean inlier ratio over all pairs, or over the matched pairs (IR > tau_2) only.

  The published 3DMatch and ETH scripts report the second ("average num inlier ratio" sums the
  ratios of the pairs above tau_2 and divides by their count); it is NaN when no pair is matched,
  as the script's division by zero is.
  """
  ratios = np.asarray(inlier_ratios, dtype=np.float64)
  if ratios.size == 0:
    raise ValueError("mean_inlier_ratio needs at least one pair.")
  if pairs == "all":
    return float(ratios.mean())
  if pairs != "matched":
    raise ValueError(f"pairs must be 'all' or 'matched', got {pairs!r}.")
  matched = ratios[ratios > tau_2]
  return float(matched.mean()) if matched.size else float("nan")


def fmr_curve_over_tau1(residuals_per_pair: Sequence[np.ndarray], tau_1s: Sequence[float],
                        tau_2: float = TAU_2) -> np.ndarray:
  """FMR at each inlier distance tau_1 (tau_2 fixed), from each pair's match residuals."""
  return np.array([feature_matching_recall([inlier_ratio(r, t) for r in residuals_per_pair], tau_2)
                   for t in tau_1s])


def fmr_curve_over_tau2(residuals_per_pair: Sequence[np.ndarray], tau_2s: Sequence[float],
                        tau_1: float = TAU_1) -> np.ndarray:
  """FMR at each inlier-ratio threshold tau_2 (tau_1 fixed), like the paper's Figure 4."""
  ratios = [inlier_ratio(r, tau_1) for r in residuals_per_pair]
  return np.array([feature_matching_recall(ratios, t) for t in tau_2s])


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
  """Unit quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation matrix."""
  r = np.asarray(rotation, dtype=np.float64)
  trace = np.trace(r)
  # Branch on the largest diagonal term so the square root never sees a tiny argument.
  if trace > 0:
    s = 2.0 * np.sqrt(1.0 + trace)
    q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s,
                  (r[1, 0] - r[0, 1]) / s])
  else:
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
    q = np.empty(4)
    q[0] = (r[k, j] - r[j, k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (r[j, i] + r[i, j]) / s
    q[1 + k] = (r[k, i] + r[i, k]) / s
  q /= np.linalg.norm(q)
  return -q if q[0] < 0 else q


def registration_rmse(estimated: np.ndarray, ground_truth: np.ndarray,
                      information: np.ndarray) -> float:
  """The 3DMatch benchmark's RMSE of an estimated transform under a gt.info matrix.

  With the error transform E = inv(T_gt) @ T_est, x = (t_E, q_E[1:4]) (translation and the
  vector part of E's unit quaternion), RMSE = sqrt(x^T Info x / Info[0, 0]): Info[0, 0] is the
  pair's number of points, so this is the root-mean-square displacement of the overlap under E
  to first order.
  """
  information = np.asarray(information, dtype=np.float64)
  if information.shape != (6, 6):
    raise InputError(f"information must be 6x6, got {information.shape}.")
  if information[0, 0] <= 0:
    raise InputError("information[0, 0] (the point count) must be positive; an all-zero gt.info "
                     "entry cannot score a registration.")
  error = np.linalg.inv(np.asarray(ground_truth, dtype=np.float64)) @ np.asarray(estimated)
  x = np.concatenate([error[:3, 3], rotation_to_quaternion(error[:3, :3])[1:]])
  return float(np.sqrt(max(x @ information @ x / information[0, 0], 0.0)))


def information_matrix(points: np.ndarray) -> np.ndarray:
  """The (6, 6) gt.info-style information matrix of a pair's overlapping source points.

  sum_p J_p^T J_p with J_p = [I, -2 [p]_x]: the first-order displacement of p under a small
  error transform (t, q) is J_p (t, q[1:4]); `registration_rmse` divides by the count (entry 0,0).
  """
  points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
  total = points.sum(axis=0)
  skew = np.array([[0, -total[2], total[1]], [total[2], 0, -total[0]], [-total[1], total[0], 0]])
  # sum_p [p]_x^T [p]_x = sum_p (|p|^2 I - p p^T)
  second = np.sum(points ** 2) * np.eye(3) - points.T @ points
  info = np.zeros((6, 6))
  info[:3, :3] = len(points) * np.eye(3)
  info[:3, 3:] = -2 * skew
  info[3:, :3] = 2 * skew
  info[3:, 3:] = 4 * second
  return info


def registration_recall(rmses: Sequence[float], threshold: float = RMSE_THRESHOLD) -> float:
  """Share of pairs whose registration RMSE is below `threshold` (0.2 m)."""
  rmses = np.asarray(rmses, dtype=np.float64)
  if rmses.size == 0:
    raise ValueError("registration_recall needs at least one pair.")
  return float(np.mean(rmses < threshold))


def rotation_error_deg(estimated: np.ndarray, ground_truth: np.ndarray) -> float:
  """Relative rotation error (RRE) in degrees between the rotation parts of two transforms."""
  r_est = np.asarray(estimated, dtype=np.float64)[:3, :3]
  r_gt = np.asarray(ground_truth, dtype=np.float64)[:3, :3]
  cos = (np.trace(r_est.T @ r_gt) - 1.0) / 2.0
  # Rounding can push the cosine past +-1 for (nearly) identical rotations: clip before arccos.
  return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(estimated: np.ndarray, ground_truth: np.ndarray) -> float:
  """Relative translation error (RTE): distance between the translation parts, in metres."""
  return float(np.linalg.norm(np.asarray(estimated)[:3, 3] - np.asarray(ground_truth)[:3, 3]))


def success_rate(rtes: Sequence[float], rres: Sequence[float], *, max_rte: float = KITTI_MAX_RTE,
                 max_rre: float = KITTI_MAX_RRE) -> float:
  """Share of pairs with RTE < max_rte and RRE < max_rre (KITTI: 2 m and 5 degrees)."""
  rtes, rres = np.asarray(rtes, dtype=np.float64), np.asarray(rres, dtype=np.float64)
  if rtes.size == 0 or rtes.shape != rres.shape:
    raise ValueError(f"success_rate needs equally many RTEs and RREs, got {rtes.shape} and "
                     f"{rres.shape}.")
  return float(np.mean((rtes < max_rte) & (rres < max_rre)))


def kitti_mean_errors(rtes: Sequence[float], rres: Sequence[float], *,
                      max_rte: float = KITTI_MAX_RTE, max_rre: float = KITTI_MAX_RRE
                      ) -> dict[str, float]:
  """The published KITTI script's mean errors: each over the pairs its own threshold accepts.

  RTE (reported in cm) is averaged over the pairs with RTE < max_rte whatever their rotation,
  RRE over the pairs with RRE < max_rre whatever their translation (`KITTI/Test/test_kitti.py`
  updates one meter per criterion). NaN where no pair passes.
  """
  rtes, rres = np.asarray(rtes, dtype=np.float64), np.asarray(rres, dtype=np.float64)
  if rtes.shape != rres.shape:
    raise ValueError(f"kitti_mean_errors needs equally many RTEs and RREs, got {rtes.shape} and "
                     f"{rres.shape}.")
  good_t, good_r = rtes[rtes < max_rte], rres[rres < max_rre]
  return {"RTE_cm": float(100 * good_t.mean()) if good_t.size else float("nan"),
          "RRE_deg": float(good_r.mean()) if good_r.size else float("nan")}
