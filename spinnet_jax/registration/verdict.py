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
  unknown = [n for n in model["features"] if n not in FEATURE_FUNCTIONS] + [
      n for n in model.get("free_space", {}).get("features", []) if n not in FREE_SPACE_FEATURES]
  if unknown:
    raise RuntimeError(f"verdict_model.json names features {unknown} this code does not compute; "
                       "refit with benchmarks/registration/fit_verdict.py.")
  return model


def _sigmoid(z):
  return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))


def _logit(x: np.ndarray, part: dict) -> float:
  """A fitted logistic part's log-odds for raw inputs x ({"mean", "scale", "weights", "bias"})."""
  standard = (np.asarray(x, np.float64) - np.asarray(part["mean"])) / np.asarray(part["scale"])
  return float(standard @ np.asarray(part["weights"]) + part["bias"])


# The free-space stage's inputs, from the first stage's log-odds and the free-space share of the
# refined transform (`free_space.free_space_share`: the larger share of either scan's points the
# transform puts in the space the other's sensor sees through).
FREE_SPACE_FEATURES: dict[str, Callable[[float, float], float]] = {
    "log_odds": lambda z, share: z,
    "free_space_share": lambda z, share: share,
    "sqrt_free_space_share": lambda z, share: math.sqrt(max(share, 0.0)),
}
# The figure that carries the share (absent or None: not measured, the first stage alone).
FREE_SPACE_FIGURE = "free_space_share"


def free_space_vector(log_odds: float, share: float, names) -> np.ndarray:
  return np.array([FREE_SPACE_FEATURES[n](log_odds, share) for n in names], np.float64)


def probability(figures: dict, model: Optional[dict] = None) -> float:
  """The model's probability for one registration's figures.

  The first stage is a logistic model of `feature_vector`. A model with a "free_space" stage
  (fitted by fit_verdict.py with --free_space) re-reads the registrations the first stage gives
  at least the stage's "from_probability" through a second logistic model of that stage's
  log-odds and the free-space share, where the figures carry one (FREE_SPACE_FIGURE: measured
  where both clouds are in their sensors' frames); elsewhere the first stage's probability
  stands.
  """
  model = fitted_model() if model is None else model
  z = first_stage_log_odds(figures, model)
  stage = model.get("free_space")
  share = figures.get(FREE_SPACE_FIGURE)
  if stage is not None and share is not None and _sigmoid(z) >= stage["from_probability"]:
    z = _logit(free_space_vector(z, float(share), stage["features"]), stage)
  return float(_sigmoid(z))


def first_stage_log_odds(figures: dict, model: Optional[dict] = None) -> float:
  """The first stage's log-odds (what the free-space stage reads), without the second stage."""
  model = fitted_model() if model is None else model
  return _logit(feature_vector(figures, model["features"]), model)


def fit_free_space_stage(log_odds: np.ndarray, shares: np.ndarray, labels: np.ndarray, *,
                         from_probability: float, l2: float = 1.0,
                         features=tuple(FREE_SPACE_FEATURES)) -> dict:
  """The free-space stage fitted on registrations whose first stage gave at least
  `from_probability` (log_odds: the first stage's, from models that did not see them; shares:
  each registration's free-space share). Returns the model's "free_space" entry."""
  log_odds, shares = np.asarray(log_odds, np.float64), np.asarray(shares, np.float64)
  chosen = _sigmoid(log_odds) >= from_probability
  if not chosen.any():
    raise ValueError(f"no registration at or above probability {from_probability} to fit the "
                     "free-space stage on")
  x = np.stack([free_space_vector(z, s, features) for z, s in zip(log_odds[chosen],
                                                                     shares[chosen])])
  return {"features": list(features), "from_probability": float(from_probability),
          **fit_logistic(x, np.asarray(labels, np.float64)[chosen], l2=l2)}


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
                   estimator: str = "", about: str = ABOUT_RETURNED,
                   free_space_share: Optional[float] = None) -> Verdict:
  """The verdict on a registration between the frame's centred clouds (transforms centred).

  The one place the figures are measured at the preset's scale (voxel = support radius / 12,
  keypoint inliers within support radius / 6), for `register` and the evaluation alike.
  `refined` must be the point-to-point refinement of `estimate` (`refinement.refine_in_frame`),
  what the model was fitted on; `search` the estimator's, its runner-up in the frame too;
  `free_space_share` that of `refined` (`free_space.free_space_share`), where measured: a figure
  (FREE_SPACE_FIGURE) that a model with a free-space stage reads.
  """
  figures = measure(frame.source_down, frame.target_down, frame.source_keypoints,
                    frame.target_keypoints, matches, estimate, refined,
                    voxel=preset.support_radius / 12, inlier_distance=preset.support_radius / 6,
                    search=search)
  if free_space_share is not None:
    figures[FREE_SPACE_FIGURE] = float(free_space_share)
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
