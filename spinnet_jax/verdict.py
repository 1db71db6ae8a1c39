"""How far to trust a registration: a calibrated probability that the transform is right.

From what a registration itself sees (no ground truth): the mutual matches, how many of them
RANSAC's transform explains, RANSAC's fitness on the keypoints, the fitness and inlier RMSE of
the final transform on the voxel-downsampled clouds, the overlap seen from the target, and how
far ICP had to move RANSAC's estimate. A logistic model of those figures gives the probability
that the transform is within the benchmark's success thresholds (3DMatch presets: RRE < 15 deg
and RTE < 30 cm; KITTI presets: RRE < 5 deg and RTE < 2 m). Distances enter in units of the
preset's voxel (support radius / 12), so the figures mean the same at every preset's scale.

The coefficients (`verdict_model.json`) were fitted by `benchmarks/fit_verdict.py`, which says on
what data and prints precision and recall on pairs of scenes it was not fitted on; docs/
registration.md has the table. The model was fitted on indoor data (3DMatch, 3DLoMatch and the
synthetic rooms) only: on KITTI-like scans it has not been validated.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import json
from typing import Optional

import numpy as np

# Success thresholds per preset family: (max RRE in degrees, max RTE in metres).
THRESHOLDS = {"indoor": (15.0, 0.30), "kitti": (5.0, 2.0)}
# A transform is called likely wrong below this probability (spinnet-register exits 3).
LIKELY_CORRECT = 0.5
FEATURES = ("log_matches", "log_inliers", "inlier_ratio", "ransac_fitness", "fitness",
            "rmse_voxels", "overlap", "log_icp_rotation_deg", "log_icp_shift_voxels")


def thresholds_for(preset) -> tuple[float, float]:
  """(max RRE deg, max RTE m) the verdict is about, for a preset (or its name)."""
  name = str(getattr(preset, "name", preset) or "")
  # kitti and 3dmatch_to_kitti register outdoor scans; kitti_to_3dmatch and eth use the indoor
  # benchmarks' thresholds.
  return THRESHOLDS["kitti" if name == "kitti" or name.endswith("to_kitti") else "indoor"]


@dataclasses.dataclass(frozen=True)
class Verdict:
  """The probability that a registration is within the success thresholds, and why.

  Attributes:
    probability: calibrated probability that RRE < max_rre_deg and RTE < max_rte_m.
    likely_correct: probability >= LIKELY_CORRECT.
    max_rre_deg: the rotation threshold the probability is about.
    max_rte_m: the translation threshold (metres).
    figures: the measured figures the model read (see `measure`).
  """

  probability: float
  likely_correct: bool
  max_rre_deg: float
  max_rte_m: float
  figures: dict

  def line(self) -> str:
    word = "likely correct" if self.likely_correct else "LIKELY WRONG"
    f = self.figures
    return (f"verdict: {word}: probability {self.probability:.2f} that RRE < "
            f"{self.max_rre_deg:g} deg and RTE < {100 * self.max_rte_m:g} cm "
            f"({f['num_inliers']} of {f['num_matches']} matches agree with RANSAC's transform, "
            f"fitness {f['fitness']:.2f}, overlap {f['overlap']:.2f})")

  def to_dict(self) -> dict:
    return {"probability": self.probability, "likely_correct": self.likely_correct,
            "max_rre_deg": self.max_rre_deg, "max_rte_m": self.max_rte_m,
            "figures": dict(self.figures)}


def measure(source_down: np.ndarray, target_down: np.ndarray, source_keypoints: np.ndarray,
            target_keypoints: np.ndarray, matches: np.ndarray, ransac_transform: np.ndarray,
            ransac_fitness: float, transform: np.ndarray, *, voxel: float,
            inlier_distance: float) -> dict:
  """The figures the verdict reads, from a finished registration (open3d for the clouds).

  Args:
    source_down: (N, 3) voxel-downsampled source.
    target_down: (M, 3) voxel-downsampled target.
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    matches: (K, 2) mutual matches (source index, target index).
    ransac_transform: RANSAC's estimate.
    ransac_fitness: RANSAC's fitness on the keypoints.
    transform: the final estimate (after ICP, or RANSAC's when there was none).
    voxel: the preset's voxel (support radius / 12).
    inlier_distance: RANSAC's inlier distance.
  """
  from spinnet_jax import metrics, registration  # pylint: disable=g-import-not-at-top  (open3d)
  matches = np.asarray(matches, np.int64).reshape(-1, 2)
  if len(matches):
    moved = metrics.transform_points(ransac_transform, np.asarray(source_keypoints)[matches[:, 0]])
    residual = np.linalg.norm(moved - np.asarray(target_keypoints)[matches[:, 1]], axis=1)
    num_inliers = int(np.sum(residual < inlier_distance))
  else:
    num_inliers = 0
  check = registration.evaluate_alignment(source_down, target_down, transform,
                                          distance_threshold=2 * voxel)
  seen_from_target = registration.evaluate_alignment(
      target_down, source_down, np.linalg.inv(transform), distance_threshold=2 * voxel)
  return {"num_matches": int(len(matches)), "num_inliers": num_inliers,
          "inlier_ratio": num_inliers / max(len(matches), 1),
          "ransac_fitness": float(ransac_fitness), "fitness": check.fitness,
          "inlier_rmse_voxels": check.inlier_rmse / voxel,
          "overlap": seen_from_target.fitness,
          "icp_rotation_deg": metrics.rotation_error_deg(transform, ransac_transform),
          "icp_shift_voxels": metrics.translation_error(transform, ransac_transform) / voxel}


def feature_vector(figures: dict) -> np.ndarray:
  """The model's inputs (`FEATURES`) from `measure`'s figures."""
  return np.array([np.log1p(figures["num_matches"]), np.log1p(figures["num_inliers"]),
                   figures["inlier_ratio"], figures["ransac_fitness"], figures["fitness"],
                   figures["inlier_rmse_voxels"], figures["overlap"],
                   np.log1p(figures["icp_rotation_deg"]),
                   np.log1p(figures["icp_shift_voxels"])], np.float64)


@functools.lru_cache(maxsize=1)
def fitted_model() -> dict:
  """The committed coefficients: {"features", "mean", "scale", "weights", "bias", "fitted_on"}."""
  path = importlib.resources.files("spinnet_jax") / "verdict_model.json"
  model = json.loads(path.read_text())
  if tuple(model["features"]) != FEATURES:
    raise RuntimeError(f"verdict_model.json was fitted on features {model['features']}, this "
                       f"code computes {FEATURES}; refit with benchmarks/fit_verdict.py.")
  return model


def probability(figures: dict, model: Optional[dict] = None) -> float:
  """The logistic model's probability for one registration's figures."""
  model = fitted_model() if model is None else model
  x = (feature_vector(figures) - np.asarray(model["mean"])) / np.asarray(model["scale"])
  z = float(x @ np.asarray(model["weights"]) + model["bias"])
  return float(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))))


def judge(figures: dict, preset, model: Optional[dict] = None) -> Verdict:
  """The `Verdict` on one registration's figures (`measure`) for a preset's thresholds."""
  p = probability(figures, model)
  max_rre, max_rte = thresholds_for(preset)
  return Verdict(p, p >= LIKELY_CORRECT, max_rre, max_rte, dict(figures))


def fit_logistic(features: np.ndarray, labels: np.ndarray, *, l2: float = 1.0,
                 iterations: int = 50) -> dict:
  """An L2-regularised logistic regression by Newton's method (numpy only).

  Args:
    features: (N, F) raw feature vectors (`feature_vector`); standardised here.
    labels: (N,) 1 for a correct registration, 0 otherwise.
    l2: ridge penalty on the standardised weights (not on the bias).
    iterations: Newton steps (it converges in far fewer on these data).

  Returns:
    {"mean", "scale", "weights", "bias"} as lists, for `probability`.
  """
  x = np.asarray(features, np.float64)
  y = np.asarray(labels, np.float64)
  mean, scale = x.mean(axis=0), x.std(axis=0)
  scale[scale == 0] = 1.0
  design = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])
  w = np.zeros(design.shape[1])
  penalty = np.full(design.shape[1], l2)
  penalty[-1] = 0.0
  for _ in range(iterations):
    p = 1.0 / (1.0 + np.exp(-np.clip(design @ w, -50, 50)))
    gradient = design.T @ (p - y) + penalty * w
    hessian = (design * (p * (1 - p))[:, None]).T @ design + np.diag(penalty) + 1e-9 * np.eye(
        len(w))
    step = np.linalg.solve(hessian, gradient)
    w -= step
    if np.abs(step).max() < 1e-10:
      break
  return {"mean": mean.tolist(), "scale": scale.tolist(), "weights": w[:-1].tolist(),
          "bias": float(w[-1])}


def judge_ransac(source_down: np.ndarray, target_down: np.ndarray, source_keypoints: np.ndarray,
                 target_keypoints: np.ndarray, matches: np.ndarray, ransac_transform: np.ndarray,
                 ransac_fitness: float, preset) -> Verdict:
  """The verdict on a RANSAC estimate that was not refined (the evaluation protocols' case).

  The figures are those `spinnet_jax.register` would see: ICP (point to point, 2 voxels) refines
  the estimate for the verdict's sake only, so the verdict reads the same figures it was fitted
  on; the estimate being judged stays RANSAC's.
  """
  from spinnet_jax import registration  # pylint: disable=g-import-not-at-top  (open3d)
  voxel = preset.support_radius / 12
  refined = registration.refine_with_icp(source_down, target_down, ransac_transform,
                                         distance_threshold=2 * voxel).transform
  figures = measure(source_down, target_down, source_keypoints, target_keypoints, matches,
                    ransac_transform, ransac_fitness, refined, voxel=voxel,
                    inlier_distance=preset.support_radius / 6)
  return judge(figures, preset)
