"""How far to trust a registration: a calibrated probability that the transform is right.

From what a registration itself sees (no ground truth): the mutual matches, how many of them
the estimate explains, its fitness on the keypoints, the fitness and inlier RMSE of the
ICP-refined transform on the voxel-downsampled clouds, the overlap seen from the target, how
far ICP had to move the estimate, and the estimator's runner-up: the best-supported hypothesis
at least 15 deg / 30 cm from the one it chose, and how its support compares (a wrong estimate
usually has a rival almost as good; a right one rarely does). Shares per keypoint, not counts,
and the keypoint count itself, so the figures mean the same at 250 and at 1,000 keypoints. A
logistic model of those figures gives the probability that the point-to-point ICP refinement of
the estimate (what `spinnet_jax.register` returns by default) has RRE < 15 deg and RTE < one
support radius (30 cm for the 3DMatch preset: the benchmark's thresholds). Distances enter in
units of the preset's voxel (support radius / 12).

The coefficients (`verdict_model.json`) were fitted by `benchmarks/registration/fit_verdict.py`
on the registrations `benchmarks/evaluation/six_scenes.py` makes (every pair of the six staged
3DMatch test scenes at 250, 500 and 1,000 keypoints, under SC2, the default RANSAC and the
published protocol), labelled by the refined transform's errors; that script prints precision
and recall on scenes it was not fitted on (docs/registration.md). The model was fitted on indoor
scans at the 3DMatch scale: for the outdoor presets the same thresholds in units of their
support radius apply (kitti: RRE < 15 deg, RTE < 2 m), unvalidated there, and the verdict line
says so.
"""

from __future__ import annotations

import functools
import importlib.resources
import json
import math
from typing import Callable, Optional

import numpy as np

from spinnet_jax.registration import refinement
from spinnet_jax.registration.frame import CentredFrame, centred_frame
# The verdict's type lives with the result types (registration/result.py); named here too.
from spinnet_jax.registration.result import Verdict

# The model's labels: RRE below this (degrees) and RTE below one support radius.
MAX_RRE_DEG = 15.0
# A transform is called likely wrong below this probability (spinnet-register exits 3), unless the
# fitted model names its own threshold ("likely_correct_threshold" in verdict_model.json: the one
# benchmarks/registration/fit_verdict.py chose from held-out scenes).
LIKELY_CORRECT = 0.5
# What the probability is about when the returned transform is the one the model was fitted on.
ABOUT_RETURNED = "this transform"
# Presets the model was not fitted at (it was fitted on indoor scans at the 3dmatch scale).
_FITTED_PRESETS = ("3dmatch",)


def thresholds_for(preset) -> tuple[float, float]:
  """(max RRE deg, max RTE m) the verdict is about for a preset: 15 deg and one support radius
  (the 3DMatch success thresholds, 15 deg / 30 cm, at the preset's scale)."""
  radius = getattr(preset, "support_radius", None)
  if radius is None:
    from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top
    radius = get_preset(str(preset)).support_radius
  return MAX_RRE_DEG, float(radius)


def rotation_between_deg(a: np.ndarray, b: np.ndarray) -> float:
  cos = (np.trace(np.asarray(a)[:3, :3].T @ np.asarray(b)[:3, :3]) - 1.0) / 2.0
  return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def measure(source_down: np.ndarray, target_down: np.ndarray, source_keypoints: np.ndarray,
            target_keypoints: np.ndarray, matches: np.ndarray, estimate: np.ndarray,
            transform: np.ndarray, *, voxel: float, inlier_distance: float,
            search: Optional[dict] = None) -> dict:
  """The figures the verdict reads, from a finished registration (open3d for the clouds).

  Every figure except the estimator's own supports is computed here from the clouds, the
  keypoints, the mutual matches and the transforms, the same way whichever estimator (RANSAC
  under either protocol, SC2) produced `estimate`.

  Args:
    source_down: (N, 3) voxel-downsampled source.
    target_down: (M, 3) voxel-downsampled target.
    source_keypoints: (Ks, 3).
    target_keypoints: (Kt, 3).
    matches: (K, 2) mutual descriptor matches (source index, target index).
    estimate: the estimator's transform (before ICP).
    transform: the point-to-point ICP refinement of `estimate` (what the model was fitted on).
    voxel: the preset's voxel (support radius / 12).
    inlier_distance: the inlier distance on keypoints (support radius / 6).
    search: the estimator's `Registration.search`: "winner_support", "runner_up_support" and
      "runner_up" (its transform in the same frame as `estimate`); None: no runner-up.
  """
  from spinnet_jax.registration import (  # pylint: disable=g-import-not-at-top  (open3d)
      alignment, metrics)
  matches = np.asarray(matches, np.int64).reshape(-1, 2)
  source_keypoints = np.asarray(source_keypoints, np.float64).reshape(-1, 3)
  target_keypoints = np.asarray(target_keypoints, np.float64).reshape(-1, 3)

  def match_inliers(t: np.ndarray) -> int:
    if not len(matches):
      return 0
    moved = metrics.transform_points(t, source_keypoints[matches[:, 0]])
    return int(np.sum(np.linalg.norm(moved - target_keypoints[matches[:, 1]], axis=1) <
                      inlier_distance))

  def keypoint_fitness(t: np.ndarray) -> float:
    # The share of source keypoints with a target keypoint within the inlier distance.
    return alignment.evaluate_alignment(source_keypoints, target_keypoints, t,
                                        distance_threshold=inlier_distance).fitness

  num_inliers = match_inliers(estimate)
  keypoint_fit = keypoint_fitness(estimate)
  check = alignment.evaluate_alignment(source_down, target_down, transform,
                                       distance_threshold=2 * voxel)
  seen_from_target = alignment.evaluate_alignment(
      target_down, source_down, np.linalg.inv(transform), distance_threshold=2 * voxel)
  figures = {"num_keypoints": int(min(len(source_keypoints), len(target_keypoints))),
             "num_matches": int(len(matches)), "num_inliers": num_inliers,
             "inlier_ratio": num_inliers / max(len(matches), 1),
             "keypoint_fitness": keypoint_fit, "fitness": check.fitness,
             "inlier_rmse_voxels": check.inlier_rmse / voxel,
             "overlap": seen_from_target.fitness,
             "icp_rotation_deg": metrics.rotation_error_deg(transform, estimate),
             "icp_shift_voxels": metrics.translation_error(transform, estimate) / voxel}
  search = search or {}
  rival = search.get("runner_up")
  winner = float(search.get("winner_support") or 0.0)
  figures.update(runner_up=rival is not None,
                 runner_up_support_ratio=(float(search.get("runner_up_support") or 0.0) /
                                          winner if rival is not None and winner > 0 else 0.0),
                 runner_up_inliers=0, runner_up_keypoint_fitness=0.0, runner_up_fitness=0.0,
                 runner_up_deg=0.0, runner_up_voxels=0.0)
  if rival is not None:
    rival = np.asarray(rival, np.float64)
    figures.update(
        runner_up_inliers=match_inliers(rival), runner_up_keypoint_fitness=keypoint_fitness(rival),
        runner_up_fitness=alignment.evaluate_alignment(source_down, target_down, rival,
                                                       distance_threshold=2 * voxel).fitness,
        runner_up_deg=rotation_between_deg(rival, estimate),
        runner_up_voxels=metrics.translation_error(rival, estimate) / voxel)
  return figures


def _share(numerator: float, denominator: float) -> float:
  return float(numerator) / denominator if denominator > 0 else 0.0


# Every input a fitted model may name, from `measure`'s figures. Shares per keypoint (not counts:
# the fit saw 250 to 1,000 keypoints and `register` may run any count) and the count's log.
FEATURE_FUNCTIONS: dict[str, Callable[[dict], float]] = {
    "match_share": lambda f: _share(f["num_matches"], max(f["num_keypoints"], 1)),
    "inlier_share": lambda f: _share(f["num_inliers"], max(f["num_keypoints"], 1)),
    "inlier_ratio": lambda f: f["inlier_ratio"],
    "keypoint_fitness": lambda f: f["keypoint_fitness"],
    "fitness": lambda f: f["fitness"],
    "rmse_voxels": lambda f: f["inlier_rmse_voxels"],
    "overlap": lambda f: f["overlap"],
    "log_icp_rotation_deg": lambda f: math.log1p(f["icp_rotation_deg"]),
    "log_icp_shift_voxels": lambda f: math.log1p(f["icp_shift_voxels"]),
    "log_keypoints": lambda f: math.log(max(f["num_keypoints"], 1)),
    "sc2": lambda f: 1.0 if f.get("estimator") == "sc2" else 0.0,
    "runner_up_support_ratio": lambda f: f.get("runner_up_support_ratio", 0.0),
    "runner_up_inlier_ratio": lambda f: _share(f.get("runner_up_inliers", 0),
                                               max(f["num_inliers"], 1)),
    "runner_up_keypoint_fitness_ratio": lambda f: _share(f.get("runner_up_keypoint_fitness", 0.0),
                                                         f["keypoint_fitness"]),
    "runner_up_fitness_ratio": lambda f: _share(f.get("runner_up_fitness", 0.0), f["fitness"]),
    "inlier_margin_share": lambda f: _share(f["num_inliers"] - f.get("runner_up_inliers", 0),
                                            max(f["num_keypoints"], 1)),
}


def feature_vector(figures: dict, names=None) -> np.ndarray:
  """The model's inputs (`names`, default the fitted model's) from `measure`'s figures."""
  names = fitted_model()["features"] if names is None else names
  return np.array([FEATURE_FUNCTIONS[n](figures) for n in names], np.float64)


@functools.lru_cache(maxsize=1)
def fitted_model() -> dict:
  """The committed coefficients: {"features", "mean", "scale", "weights", "bias", "fitted_on"}."""
  path = importlib.resources.files("spinnet_jax.registration") / "verdict_model.json"
  model = json.loads(path.read_text())
  unknown = [n for n in model["features"] if n not in FEATURE_FUNCTIONS]
  if unknown:
    raise RuntimeError(f"verdict_model.json names features {unknown} this code does not compute; "
                       "refit with benchmarks/registration/fit_verdict.py.")
  return model


def probability(figures: dict, model: Optional[dict] = None) -> float:
  """The logistic model's probability for one registration's figures."""
  model = fitted_model() if model is None else model
  x = (feature_vector(figures, model["features"]) - np.asarray(model["mean"])) / np.asarray(
      model["scale"])
  z = float(x @ np.asarray(model["weights"]) + model["bias"])
  return float(1.0 / (1.0 + np.exp(-np.clip(z, -50, 50))))


def likely_correct_threshold(model: Optional[dict] = None) -> float:
  """The probability from which a registration is called likely correct under `model`."""
  model = fitted_model() if model is None else model
  return float(model.get("likely_correct_threshold", LIKELY_CORRECT))


def judge(figures: dict, preset, model: Optional[dict] = None, *, estimator: str = "",
          about: str = ABOUT_RETURNED) -> Verdict:
  """The `Verdict` on one registration's figures (`measure`) for a preset's thresholds."""
  if estimator:
    figures = {**figures, "estimator": estimator}
  p = probability(figures, model)
  max_rre, max_rte = thresholds_for(preset)
  name = str(getattr(preset, "name", preset) or "")
  return Verdict(p, p >= likely_correct_threshold(model), max_rre, max_rte, dict(figures),
                 estimator=estimator, about=about, validated=name in _FITTED_PRESETS)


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


def judge_in_frame(frame: CentredFrame, matches: np.ndarray, estimate: np.ndarray,
                   refined: np.ndarray, preset, *, search: Optional[dict] = None,
                   estimator: str = "", about: str = ABOUT_RETURNED) -> Verdict:
  """The verdict on a registration between the frame's centred clouds (transforms centred).

  The one place the figures are measured at the preset's scale (voxel = support radius / 12,
  keypoint inliers within support radius / 6), for `register` and the evaluation alike.
  `refined` must be the point-to-point refinement of `estimate` (`refinement.refine_in_frame`),
  what the model was fitted on; `search` the estimator's, its runner-up in the frame too.
  """
  figures = measure(frame.source_down, frame.target_down, frame.source_keypoints,
                    frame.target_keypoints, matches, estimate, refined,
                    voxel=preset.support_radius / 12, inlier_distance=preset.support_radius / 6,
                    search=search)
  return judge(figures, preset, estimator=estimator, about=about)


def judge_estimate(source_down: np.ndarray, target_down: np.ndarray,
                   source_keypoints: np.ndarray, target_keypoints: np.ndarray,
                   matches: np.ndarray, estimate: np.ndarray, preset, *,
                   search: Optional[dict] = None,
                   estimator: str = "") -> tuple[Verdict, np.ndarray]:
  """The verdict on an estimate that was not refined (the evaluation protocols' case).

  The figures are those `spinnet_jax.register` would see: ICP (`refine_in_frame`) refines the
  estimate for the verdict's sake only, so the verdict reads the figures it was fitted on, and its
  probability is about the refined transform, as it is in `register`. `search` is the
  estimator's, with its runner-up in the clouds' frame. Returns the verdict and that refined
  transform (in the clouds' frame); the estimate being scored stays the estimator's.
  """
  frame = centred_frame(source_down, target_down, source_keypoints, target_keypoints, estimate)
  refined = refinement.refine_in_frame(frame, frame.estimate, preset)
  if search and search.get("runner_up") is not None:
    search = {**search, "runner_up": frame.to_centred(search["runner_up"])}
  return (judge_in_frame(frame, matches, frame.estimate, refined, preset, search=search,
                         estimator=estimator, about="its point-to-point ICP refinement"),
          frame.to_user(refined))
