"""How far to trust a registration: a calibrated probability that the transform is right.

From what a registration itself sees (no ground truth): the mutual matches, how many of them
the estimate explains, its fitness on the keypoints, the fitness and inlier RMSE of the
ICP-refined transform on the voxel-downsampled clouds, the overlap seen from the target, and how
far ICP had to move the estimate. A logistic model of those figures gives the probability that
the refined transform (what `spinnet_jax.register` returns) is within the benchmark's success
thresholds (3DMatch presets: RRE < 15 deg and RTE < 30 cm; KITTI presets: RRE < 5 deg and RTE <
2 m). Distances enter in units of the
preset's voxel (support radius / 12), so the figures mean the same at every preset's scale.

The coefficients (`verdict_model.json`) were fitted by `benchmarks/registration/fit_verdict.py`
on the registrations `benchmarks/evaluation/six_scenes.py` makes (every pair of the six staged
3DMatch test scenes, under SC2, the default RANSAC and the published protocol), labelled by the
refined transform's errors, and that script prints precision and recall on scenes it was not
fitted on; docs/registration.md has the table. The model was fitted on
indoor data only: on KITTI-like scans it has not been validated.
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
# A transform is called likely wrong below this probability (spinnet-register exits 3), unless the
# fitted model names its own threshold ("likely_correct_threshold" in verdict_model.json: the one
# benchmarks/registration/fit_verdict.py chose so that held-out "likely correct" calls are right
# 95 % of the time).
LIKELY_CORRECT = 0.5
FEATURES = ("match_share", "inlier_share", "inlier_ratio", "keypoint_fitness", "fitness",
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
    likely_correct: probability >= the model's threshold (`likely_correct_threshold`).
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
            target_keypoints: np.ndarray, matches: np.ndarray, estimate: np.ndarray,
            transform: np.ndarray, *, voxel: float, inlier_distance: float) -> dict:
  """The figures the verdict reads, from a finished registration (open3d for the clouds).

  Every figure is computed here from the clouds, the keypoints, the mutual matches and the two
  transforms, the same way whichever estimator (RANSAC under either protocol, SC2) produced
  `estimate`: nothing is taken from the estimator's own score.

  Args:
    source_down: (N, 3) voxel-downsampled source.
    target_down: (M, 3) voxel-downsampled target.
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    matches: (K, 2) mutual descriptor matches (source index, target index).
    estimate: the estimator's transform (before ICP).
    transform: the final estimate (after ICP, or `estimate` when there was none).
    voxel: the preset's voxel (support radius / 12).
    inlier_distance: the inlier distance on keypoints (support radius / 6).
  """
  from spinnet_jax.registration import (  # pylint: disable=g-import-not-at-top  (open3d)
      alignment, metrics)
  matches = np.asarray(matches, np.int64).reshape(-1, 2)
  source_keypoints = np.asarray(source_keypoints, np.float64).reshape(-1, 3)
  target_keypoints = np.asarray(target_keypoints, np.float64).reshape(-1, 3)
  if len(matches):
    moved = metrics.transform_points(estimate, source_keypoints[matches[:, 0]])
    residual = np.linalg.norm(moved - target_keypoints[matches[:, 1]], axis=1)
    num_inliers = int(np.sum(residual < inlier_distance))
  else:
    num_inliers = 0
  # The share of source keypoints with a target keypoint within the inlier distance.
  keypoint_fit = alignment.evaluate_alignment(source_keypoints, target_keypoints, estimate,
                                              distance_threshold=inlier_distance)
  check = alignment.evaluate_alignment(source_down, target_down, transform,
                                       distance_threshold=2 * voxel)
  seen_from_target = alignment.evaluate_alignment(
      target_down, source_down, np.linalg.inv(transform), distance_threshold=2 * voxel)
  return {"num_keypoints": int(min(len(source_keypoints), len(target_keypoints))),
          "num_matches": int(len(matches)), "num_inliers": num_inliers,
          "inlier_ratio": num_inliers / max(len(matches), 1),
          "keypoint_fitness": keypoint_fit.fitness, "fitness": check.fitness,
          "inlier_rmse_voxels": check.inlier_rmse / voxel,
          "overlap": seen_from_target.fitness,
          "icp_rotation_deg": metrics.rotation_error_deg(transform, estimate),
          "icp_shift_voxels": metrics.translation_error(transform, estimate) / voxel}


def feature_vector(figures: dict) -> np.ndarray:
  """The model's inputs (`FEATURES`) from `measure`'s figures."""
  # Matches and inliers per keypoint, not counts: the fit saw 250 keypoints a cloud, `register`
  # defaults to 1,000, and a count would carry the fit's keypoint number into the probability.
  keypoints = max(int(figures["num_keypoints"]), 1)
  return np.array([figures["num_matches"] / keypoints, figures["num_inliers"] / keypoints,
                   figures["inlier_ratio"], figures["keypoint_fitness"], figures["fitness"],
                   figures["inlier_rmse_voxels"], figures["overlap"],
                   np.log1p(figures["icp_rotation_deg"]),
                   np.log1p(figures["icp_shift_voxels"])], np.float64)


@functools.lru_cache(maxsize=1)
def fitted_model() -> dict:
  """The committed coefficients: {"features", "mean", "scale", "weights", "bias", "fitted_on"}."""
  path = importlib.resources.files("spinnet_jax.registration") / "verdict_model.json"
  model = json.loads(path.read_text())
  if tuple(model["features"]) != FEATURES:
    raise RuntimeError(f"verdict_model.json was fitted on features {model['features']}, this "
                       f"code computes {FEATURES}; refit with "
                       "benchmarks/registration/fit_verdict.py.")
  return model


def probability(figures: dict, model: Optional[dict] = None) -> float:
  """The logistic model's probability for one registration's figures."""
  model = fitted_model() if model is None else model
  x = (feature_vector(figures) - np.asarray(model["mean"])) / np.asarray(model["scale"])
  z = float(x @ np.asarray(model["weights"]) + model["bias"])
  return float(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))))


def likely_correct_threshold(model: Optional[dict] = None) -> float:
  """The probability from which a registration is called likely correct under `model`."""
  model = fitted_model() if model is None else model
  return float(model.get("likely_correct_threshold", LIKELY_CORRECT))


def judge(figures: dict, preset, model: Optional[dict] = None) -> Verdict:
  """The `Verdict` on one registration's figures (`measure`) for a preset's thresholds."""
  p = probability(figures, model)
  max_rre, max_rte = thresholds_for(preset)
  return Verdict(p, p >= likely_correct_threshold(model), max_rre, max_rte, dict(figures))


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


def refine_in_frame(frame: "CentredFrame", estimate: np.ndarray, preset,
                    method: Optional[str] = "point_to_point") -> np.ndarray:
  """ICP from `estimate` between the frame's centred clouds, as `register` runs it (centred).

  Within 2 voxels (support radius / 6), point to point or point to plane; `method=None` keeps
  the estimate (`register(..., icp=False)`).
  """
  if method is None:
    return np.asarray(estimate, np.float64)
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top  (open3d)
  return alignment.refine_with_icp(
      frame.source_down, frame.target_down, estimate,
      distance_threshold=2 * (preset.support_radius / 12),
      point_to_plane=method == "point_to_plane").transform


def judge_in_frame(frame: "CentredFrame", matches: np.ndarray, estimate: np.ndarray,
                   refined: np.ndarray, preset) -> Verdict:
  """The verdict on a registration between the frame's centred clouds (both transforms centred).

  The one place the figures are measured at the preset's scale (voxel = support radius / 12,
  keypoint inliers within support radius / 6), for `register` and the evaluation alike.
  """
  figures = measure(frame.source_down, frame.target_down, frame.source_keypoints,
                    frame.target_keypoints, matches, estimate, refined,
                    voxel=preset.support_radius / 12, inlier_distance=preset.support_radius / 6)
  return judge(figures, preset)


def refine(source_down: np.ndarray, target_down: np.ndarray, estimate: np.ndarray,
           preset) -> np.ndarray:
  """The ICP refinement the verdict reads, as `spinnet_jax.register` runs it, in the clouds' frame.

  Point to point within 2 voxels (support radius / 6), each cloud centred on its downsampled
  points' mean first (float64), so the result does not depend on where the clouds lie. The
  verdict's label is about this transform: `register` returns it, and the evaluation rows record
  its errors (`refined_rre`, `refined_rte`) beside the estimate's.
  """
  frame = centred_frame(source_down, target_down, source_down[:0], target_down[:0], estimate)
  return frame.to_user(refine_in_frame(frame, frame.estimate, preset))


def judge_estimate(source_down: np.ndarray, target_down: np.ndarray,
                   source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                   matches: np.ndarray, estimate: np.ndarray,
                   preset) -> tuple[Verdict, np.ndarray]:
  """The verdict on an estimate that was not refined (the evaluation protocols' case).

  The figures are those `spinnet_jax.register` would see: ICP (`refine_in_frame`) refines the
  estimate for the verdict's sake only, so the verdict reads the figures it was fitted on, and its
  probability is about the refined transform, as it is in `register`. Returns the verdict and
  that refined transform (in the clouds' frame); the estimate being scored stays the
  estimator's.
  """
  frame = centred_frame(source_down, target_down, source_keypoints, target_keypoints, estimate)
  refined = refine_in_frame(frame, frame.estimate, preset)
  return judge_in_frame(frame, matches, frame.estimate, refined, preset), frame.to_user(refined)


@dataclasses.dataclass(frozen=True)
class CentredFrame:
  """A pair of clouds moved so that each is centred on its downsampled points' mean (float64).

  `estimate` is the given transform expressed between the centred frames;
  `to_user(T)` takes a transform between the centred frames back to the clouds' own.
  """

  source_centre: np.ndarray
  target_centre: np.ndarray
  source_down: np.ndarray
  target_down: np.ndarray
  source_keypoints: np.ndarray
  target_keypoints: np.ndarray
  estimate: Optional[np.ndarray]

  def to_user(self, transform: np.ndarray) -> np.ndarray:
    return _shift(self.target_centre) @ np.asarray(transform, np.float64) @ _shift(
        -self.source_centre)

  def to_centred(self, transform: np.ndarray) -> np.ndarray:
    return _shift(-self.target_centre) @ np.asarray(transform, np.float64) @ _shift(
        self.source_centre)


def _shift(offset: np.ndarray) -> np.ndarray:
  out = np.eye(4)
  out[:3, 3] = offset
  return out


def centred_frame(source_down, target_down, source_keypoints, target_keypoints,
                  estimate=None) -> CentredFrame:
  """Centres both clouds (and keypoints) on their own downsampled mean, in float64."""
  source_down = np.asarray(source_down, np.float64).reshape(-1, 3)
  target_down = np.asarray(target_down, np.float64).reshape(-1, 3)
  c_s = source_down.mean(axis=0) if len(source_down) else np.zeros(3)
  c_t = target_down.mean(axis=0) if len(target_down) else np.zeros(3)
  frame = CentredFrame(c_s, c_t, source_down - c_s, target_down - c_t,
                       np.asarray(source_keypoints, np.float64).reshape(-1, 3) - c_s,
                       np.asarray(target_keypoints, np.float64).reshape(-1, 3) - c_t, None)
  if estimate is None:
    return frame
  return dataclasses.replace(frame, estimate=frame.to_centred(estimate))
