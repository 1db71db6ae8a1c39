"""The transform from two described clouds: SC2-PCR or RANSAC, one call for `register` and the
benchmarks alike.

`estimate(...)` is what `spinnet_jax.register` runs between its centred clouds and what
`evaluate.py` (`spinnet_jax.evaluation.runner`) runs on every pair, so the benchmark measures what
users get. "sc2": SC2-PCR (`spinnet_jax.registration.sc2`) on the nearest descriptors both ways,
the most distinctive rows (ratio test) kept where there are more than it reads; its distances
scale with the RANSAC inlier distance (3DMatch: 0.05 m -> SC2's 0.10 m). "ransac": the loop of
`rules` (default `ransac.CURRENT`, today's open3d) on the mutual matches, or on every source
keypoint's nearest target descriptor (`correspondences="features"`, the published ETH / KITTI
scripts). Either way a result that cannot be a transform (no consensus; SC2 inliers on a line)
raises `RegistrationError` with what was found.
"""

from __future__ import annotations

import numpy as np

from spinnet_jax.errors import InputError, RegistrationError
from spinnet_jax.registration import metrics, ransac, sc2
from spinnet_jax.registration.result import Registration

ESTIMATORS = ("sc2", "ransac")
RANSAC_CORRESPONDENCES = ("mutual", "features")


def check_estimator(estimator: str) -> str:
  if estimator not in ESTIMATORS:
    raise InputError(f"estimator={estimator!r}: choose one of {', '.join(ESTIMATORS)}.")
  return estimator


def sc2_settings(distance: float) -> sc2.SC2Settings:
  """SC2-PCR's settings for a RANSAC inlier distance (3DMatch's 0.05 m gives the authors' 0.10 m
  inlier distance and compatibility)."""
  return sc2.SC2Settings().scaled(distance * 6 / 0.30)


def estimate(estimator: str, source_keypoints: np.ndarray, target_keypoints: np.ndarray,
             source_descriptors: np.ndarray, target_descriptors: np.ndarray,
             matches: np.ndarray, *, distance: float, seed: int,
             rules: ransac.RansacRules = ransac.CURRENT, ransac_n: int = 3,
             correspondences: str = "mutual") -> Registration:
  """The estimator's `Registration`, its transform mapping source into target.

  Args:
    estimator: "sc2" or "ransac".
    source_keypoints, target_keypoints: (Ks, 3), (Kt, 3), used as given (`register` centres
      them first).
    source_descriptors, target_descriptors: their descriptors.
    matches: (M, 2) mutual descriptor matches (RANSAC's input under "mutual").
    distance: the RANSAC inlier distance (support radius / 6); SC2's scale follows it.
    seed: RANSAC's samples.
    rules, ransac_n, correspondences: RANSAC's loop, sample size and input.

  Returns:
    A `Registration` whose `search` adds "correspondences" (rows the estimator read).

  Raises:
    RegistrationError: no consensus: RANSAC scored nothing, SC2 found fewer than 3 inliers, or
      SC2's inliers lie on a line (the rotation about it is undetermined).
  """
  check_estimator(estimator)
  metrics.check_finite("register", source_keypoints=source_keypoints,
                       target_keypoints=target_keypoints)
  if estimator == "ransac":
    if correspondences not in RANSAC_CORRESPONDENCES:
      raise InputError(f"correspondences={correspondences!r}: choose one of "
                       f"{', '.join(RANSAC_CORRESPONDENCES)}.")
    corres = (np.asarray(matches, np.int64).reshape(-1, 2) if correspondences == "mutual" else
              ransac.nearest_descriptor_correspondences(source_descriptors, target_descriptors))
    result = ransac.ransac(source_keypoints, target_keypoints, corres, distance=distance,
                           rules=rules, ransac_n=ransac_n, seed=seed)
    if result.fitness <= 0:
      raise RegistrationError(f"RANSAC found no consensus among {len(corres)} "
                              f"{'mutual matches' if correspondences == 'mutual' else 'matches'}.")
    return result
  corres, ratio = metrics.nearest_correspondences(source_descriptors, target_descriptors,
                                                  with_ratio=True)
  source_keypoints = np.asarray(source_keypoints, np.float64)
  target_keypoints = np.asarray(target_keypoints, np.float64)
  result = sc2.sc2_pcr(source_keypoints[corres[:, 0]], target_keypoints[corres[:, 1]],
                       sc2_settings(distance), priority=-ratio)
  found = result.search
  if found["num_inliers"] < 3:
    raise RegistrationError(f"SC2 found no consensus among {len(corres)} correspondences "
                            f"({found['num_inliers']} inliers).")
  if found["degenerate"]:
    raise RegistrationError(
        f"SC2's {found['num_inliers']} inliers lie along a line (second spread "
        f"{found['spread']:.3g}, below {sc2_settings(distance).min_spread:.3g}): the rotation "
        "about it is not determined.")
  return result
