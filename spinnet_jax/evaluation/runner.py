"""The evaluation protocols, run on any `RegistrationDataset` with any descriptor.

`evaluate(dataset, backend, protocol)` describes every fragment once (cached on disk per fragment,
keyed by the descriptor, the points and the keypoints, so a rerun with other thresholds, or the
other protocol, is matching only), matches each pair by mutual nearest neighbours, and scores it:
inlier ratio and feature matching recall at (tau_1, tau_2), registration by RANSAC with the
3DMatch RMSE criterion (gt.info) or KITTI's RTE/RRE thresholds. The rules (which RANSAC, how IR
and the KITTI errors are averaged) are the `Protocol`'s, `default` or `published`
(`spinnet_jax.evaluation.protocols`). The result is one JSON-able dict holding the protocol,
per-pair numbers, per-scene summaries with mean and std over scenes, and FMR curves over tau_1 and
tau_2; `format_table` and `plot_curves` (in `spinnet_jax.evaluation.report`) turn it into the
paper's table and Figure 4.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time
from typing import Optional

import numpy as np

from spinnet_jax.registration import alignment, estimation, free_space, metrics, refinement
from spinnet_jax.registration import frame as frame_lib, verdict as verdict_lib
from spinnet_jax.registration.result import Registration
from spinnet_jax.datasets.base import RegistrationDataset, fragment_seed
from spinnet_jax.errors import InputError, RegistrationError
# spinnet_backend is re-exported.
from spinnet_jax.storage.backends import DescriptorBackend, spinnet_backend  # noqa: F401
from spinnet_jax.storage.descriptor_cache import DescriptorCache
from spinnet_jax.progress import progress
from spinnet_jax.evaluation.protocols import Protocol

logger = logging.getLogger(__name__)

TAU_1_GRID = tuple(np.round(np.arange(0.01, 0.2001, 0.01), 3))
TAU_2_GRID = tuple(np.round(np.arange(0.0, 0.2001, 0.01), 3))


def fpfh_backend(support_radius: float) -> DescriptorBackend:
  """The FPFH baseline (open3d) at the same support radius as SpinNet's preset."""

  def describe(points, keypoints, seed):
    del seed  # FPFH is deterministic
    return alignment.fpfh_descriptors(points, keypoints, support_radius=support_radius)

  return DescriptorBackend(identity=f"fpfh:r={support_radius:g}", describe=describe, name="fpfh",
                           label=f"FPFH (r = {support_radius:g} m)")


def describe_fragments(dataset: RegistrationDataset, backend: DescriptorBackend,
                       protocol: Protocol, cache: DescriptorCache, fragments=None) -> dict:
  """{fragment key: (keypoints, descriptors)} for every fragment the pairs use (or `fragments`)."""
  out = {}
  fragments = dataset.fragments if fragments is None else fragments
  # None: every keypoint of the files (a data set that samples needs a count: 5000 then).
  count = protocol.num_keypoints
  for n, key in enumerate(progress(fragments, desc=f"describing ({backend.name})"), start=1):
    start = time.perf_counter()
    points = dataset.load_points(key)
    has_file = dataset.has_keypoint_file(key)
    order = dataset.keypoint_order(key)
    if protocol.keypoints_with_replacement and not has_file:
      keypoints = dataset.keypoints(key, points, count or 5000, replace=True)
      order += ":with-replacement"
    elif (protocol.shared_subsets or count is None) and has_file:
      # Shared per-pair subsets (published 3DMatch) are drawn at matching time: describe every
      # keypoint of the file here.
      keypoints = dataset.keypoints(key, points, 2**31 - 1)
      order += ":all"  # the whole file in its own order, not a prefix of a subset's order
    else:
      keypoints = dataset.keypoints(key, points, count or 5000)
    hits = cache.hits
    descriptors = cache.get_or_compute(backend, points, keypoints,
                                       dataset.seed_of(key, points, protocol.seed),
                                       order=order)
    if descriptors.shape[0] != keypoints.shape[0]:
      raise RuntimeError(f"{backend.name} returned {descriptors.shape[0]} descriptors for "
                         f"{keypoints.shape[0]} keypoints of {key}.")
    out[key] = (keypoints, descriptors)
    logger.info("[%d/%d] %s/%s: %d points, %d keypoints, %s in %.1f s", n, len(fragments), *key,
                 len(points), len(keypoints), "cached" if cache.hits > hits else "described",
                 time.perf_counter() - start)
  return out


def _pair_keypoints(pair, described: dict, protocol: Protocol):
  """The registration's source and target keypoints and descriptors, and the true transform.

  Under `swap_pairs` (the scripts' direction) the source is the pair's target fragment, i of
  gt.log's "i j", and the truth the inverse of the pair's. The 3DMatch script draws one index set
  of --num_keypoints rows from the source's keypoint file and applies it to both fragments, anew
  for each pair.
  """
  source_key, target_key, truth = pair.source_key, pair.target_key, pair.transform
  if protocol.swap_pairs:
    source_key, target_key, truth = target_key, source_key, np.linalg.inv(pair.transform)
  (src_kp, src_desc), (tgt_kp, tgt_desc) = described[source_key], described[target_key]
  if protocol.shared_subsets and protocol.num_keypoints is not None and \
      len(src_kp) > protocol.num_keypoints:
    if len(tgt_kp) < len(src_kp):
      raise InputError(f"{pair.name}: a shared keypoint subset needs the target to have as many "
                       f"keypoints as the source ({len(tgt_kp)} < {len(src_kp)}).")
    rng = np.random.default_rng([protocol.seed, fragment_seed(protocol.seed, source_key),
                                 fragment_seed(protocol.seed, target_key)])
    take = rng.choice(len(src_kp), protocol.num_keypoints, replace=False)
    src_kp, src_desc, tgt_kp, tgt_desc = src_kp[take], src_desc[take], tgt_kp[take], tgt_desc[take]
  return src_kp, src_desc, tgt_kp, tgt_desc, truth, source_key


def pair_ransac_seed(protocol: Protocol, pair) -> int:
  """The seed of one pair's RANSAC: the protocol's seed and the pair, not the pair order."""
  return fragment_seed(protocol.seed, (pair.scene, f"{pair.source}->{pair.target}"))


def evaluate_pair(pair, described: dict, protocol: Protocol, criterion: str,
                  clouds: Optional[dict] = None, preset=None) -> tuple[dict, np.ndarray]:
  """Every per-pair number of the protocol, plus the match residuals (for the curves).

  With `clouds` ({fragment key: voxel-downsampled points}) and the descriptor's `preset`, a
  registered pair also carries the verdict on the estimator's estimate refined by ICP, as
  `register` refines it (`spinnet_jax.registration.verdict`): its probability of being within the
  success thresholds, from what the registration itself sees.
  """
  src_kp, src_desc, tgt_kp, tgt_desc, truth, moved = _pair_keypoints(pair, described, protocol)
  rounds = protocol.keypoint_rounds or (max(len(src_kp), len(tgt_kp)),)
  for count in rounds:
    # Adaptive keypoints (register's adaptive:START:CAP[:STOP]): the first `count` of each
    # fragment's nested keypoints, doubled until the verdict's probability reaches the stop.
    row, residuals = _evaluate_prefix(pair, src_kp[:count], src_desc[:count], tgt_kp[:count],
                                      tgt_desc[:count], truth, moved, protocol, criterion,
                                      clouds, preset)
    if row.get("verdict_probability", 0.0) >= protocol.keypoint_stop or count == rounds[-1]:
      break
  if protocol.keypoint_rounds:
    row.update(keypoint_rounds=[k for k in rounds if k <= count],
               patches_described=int(min(count, len(src_kp)) + min(count, len(tgt_kp))))
  return row, residuals


def _evaluate_prefix(pair, src_kp, src_desc, tgt_kp, tgt_desc, truth, moved, protocol, criterion,
                     clouds, preset) -> tuple[dict, np.ndarray]:
  """`evaluate_pair` on these keypoints (and descriptors) of the source and target."""
  matches = metrics.mutual_nearest_neighbours(src_desc, tgt_desc)
  residuals = metrics.match_residuals(src_kp, tgt_kp, matches, truth)
  row = {"scene": pair.scene, "source": pair.source, "target": pair.target,
         "overlap": pair.overlap, "num_matches": int(len(matches)),
         "num_inliers": int(np.sum(residuals < protocol.tau_1)),
         "inlier_ratio": metrics.inlier_ratio(residuals, protocol.tau_1)}
  row["matched"] = bool(row["inlier_ratio"] > protocol.tau_2)
  if protocol.register and criterion in ("rmse", "rte_rre"):
    # As `register` runs it (registration/estimation.py): between clouds centred in float64,
    # in the estimator's own direction (its source cloud, keypoints and transform).
    other = pair.target_key if moved == pair.source_key else pair.source_key
    down = clouds if clouds is not None else {moved: src_kp, other: tgt_kp}
    frame = frame_lib.centred_frame(down[moved], down[other], src_kp, tgt_kp)
    start = time.perf_counter()
    try:
      found, failure = estimation.estimate(
          protocol.estimator, frame.source_keypoints, frame.target_keypoints, src_desc, tgt_desc,
          matches, distance=protocol.ransac_distance, seed=pair_ransac_seed(protocol, pair),
          rules=protocol.ransac_rules(), ransac_n=protocol.ransac_n,
          correspondences=protocol.ransac_matches), None
    except RegistrationError as e:  # counted as a failed registration, as `register` raises
      found, failure = Registration(np.eye(4), estimator=protocol.estimator), str(e)
    seconds = time.perf_counter() - start
    # A failed registration is the identity in the clouds' own frame (what the scores read).
    transform = np.eye(4) if failure else frame.to_user(found.transform)
    details = {k: v for k, v in found.search.items() if k != "runner_up"}
    # Scored in the pair's direction (x_target = T x_source), whichever fragment was moved.
    estimate = transform if not protocol.swap_pairs else np.linalg.inv(transform)
    row.update(estimated_transform=estimate.round(8).ravel().tolist(),
               rte=metrics.translation_error(estimate, pair.transform),
               rre=metrics.rotation_error_deg(estimate, pair.transform),
               estimator=protocol.estimator, estimate_s=seconds, ransac_source=moved[1],
               estimator_fitness=found.fitness, search=details,
               **({"ransac_s": seconds} if protocol.estimator == "ransac" else {}),
               **({"failed": failure} if failure else {}))
    if criterion == "rmse" and pair.information is not None:
      info_frame = pair.information_frame
      rmse = metrics.registration_rmse(estimate @ info_frame, pair.transform @ info_frame,
                                       pair.information)
      row.update(rmse=rmse, eligible=bool(pair.registration_eligible),
                 registered=bool(rmse < protocol.rmse_threshold and not failure))
    elif criterion == "rte_rre":
      row.update(eligible=True, registered=bool(row["rte"] < protocol.max_rte and
                                                row["rre"] < protocol.max_rre and not failure))
    if clouds is not None and preset is not None and not failure:
      refined = refinement.refine_in_frame(frame, found.transform, preset)
      # The free-space share with each fragment's sensor at its origin, as `register` measures
      # it by default (3DMatch's fragments are in their first camera's frame).
      judged = verdict_lib.judge_in_frame(
          frame, matches, found.transform, refined, preset, search=found.search,
          estimator=protocol.estimator, free_space_share=free_space.share_in_frame(
              frame, refined, (None, None), preset.support_radius))
      # The errors of the transform the verdict is about (ICP-refined, as `register` returns
      # it), in the pair's direction like the estimate's.
      refined = frame.to_user(refined)
      refined = refined if not protocol.swap_pairs else np.linalg.inv(refined)
      row.update(verdict_probability=judged.probability,
                 verdict_likely_correct=judged.likely_correct, verdict_figures=judged.figures,
                 refined_rte=metrics.translation_error(refined, pair.transform),
                 refined_rre=metrics.rotation_error_deg(refined, pair.transform))
  return row, residuals


def _verdict_inputs(dataset, backend, protocol, described) -> tuple:
  """(preset, {fragment key: voxel-downsampled points}) for the per-pair verdicts, or Nones."""
  if not protocol.register:
    return None, None
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top
  preset = backend.preset or get_preset(dataset.default_preset)
  clouds = {}
  for key in described:
    points = dataset.load_points(key)
    clouds[key] = keypoints_lib.voxel_downsample(points, preset.support_radius / 12)
  return preset, clouds


def _summary(rows: list[dict], residuals: list[np.ndarray], protocol: Protocol) -> dict:
  ratios = [r["inlier_ratio"] for r in rows]
  matched = [r for r in rows if r["matched"]]
  out = {"pairs": len(rows),
         "FMR": metrics.feature_matching_recall(ratios, protocol.tau_2),
         "matches": float(np.mean([r["num_matches"] for r in rows])),
         # The scripts' "average num inliers": over the matched pairs.
         "inliers_matched": (float(np.mean([r["num_inliers"] for r in matched])) if matched
                             else float("nan"))}
  inlier_ratio = metrics.mean_inlier_ratio(ratios, protocol.tau_2, protocol.ir_pairs)
  # NaN: the published average has no matched pair to average; the script prints nan.
  if inlier_ratio == inlier_ratio or protocol.script_means:
    out["IR"] = inlier_ratio
  scored = [r for r in rows if r.get("eligible")]
  if scored:
    out["RR"] = float(np.mean([r["registered"] for r in scored]))
    out["registration_pairs"] = len(scored)
    if protocol.kitti_errors == "per_criterion" and "rmse" not in scored[0]:  # KITTI criterion
      errors = metrics.kitti_mean_errors([r["rte"] for r in scored], [r["rre"] for r in scored],
                                         max_rte=protocol.max_rte, max_rre=protocol.max_rre)
      out.update({k: v for k, v in errors.items() if v == v})  # NaN: no pair under a threshold
    else:
      good = [r for r in scored if r["registered"]]
      if good:
        out["RTE_cm"] = float(np.mean([100 * r["rte"] for r in good]))
        out["RRE_deg"] = float(np.mean([r["rre"] for r in good]))
  out["curves"] = {
      "tau_1": list(TAU_1_GRID),
      "fmr_over_tau_1": metrics.fmr_curve_over_tau1(residuals, TAU_1_GRID, protocol.tau_2).tolist(),
      "tau_2": list(TAU_2_GRID),
      "fmr_over_tau_2": metrics.fmr_curve_over_tau2(residuals, TAU_2_GRID, protocol.tau_1).tolist()}
  return out


def describe_share(dataset: RegistrationDataset, backend: DescriptorBackend, protocol: Protocol,
                   cache_dir: Optional[pathlib.Path]) -> int:
  """Describes this process's share of the fragments into the shared cache; returns its size.

  In a job of several processes (`spinnet_jax.distributed`) each process calls this, then they
  wait for each other, and process 0 alone runs `evaluate`, whose every fragment is then a cache
  hit: the same descriptors, keypoints and seeds as one process computes.
  """
  if cache_dir is None:
    raise InputError("several processes hand their descriptors to process 0 through the "
                     "descriptor cache: drop --nocache (or give --cache_dir on a shared disk).")
  from spinnet_jax import distributed  # pylint: disable=g-import-not-at-top
  share = distributed.process_share(dataset.fragments)
  describe_fragments(dataset, backend, protocol, DescriptorCache(cache_dir), fragments=share)
  return len(share)


def evaluate(dataset: RegistrationDataset, backend: DescriptorBackend, protocol: Protocol, *,
             cache_dir: Optional[pathlib.Path] = None) -> dict:
  """Runs the protocol; returns {"protocol", "scenes", "mean", "std", "overall", "pairs"}."""
  for line in protocol.lines(dataset, backend):
    logger.info("%s", line)
  start = time.perf_counter()
  cache = DescriptorCache(cache_dir)
  described = describe_fragments(dataset, backend, protocol, cache)
  describe_seconds = time.perf_counter() - start
  pairs, ground_truth = dataset.pairs, None
  if protocol.refine_ground_truth and dataset.success_criterion == "rte_rre":
    from spinnet_jax.registration import (  # pylint: disable=g-import-not-at-top
        ground_truth as ground_truth_lib)
    pairs, ground_truth = ground_truth_lib.refine_pairs(
        dataset, None if cache_dir is None else pathlib.Path(cache_dir) / "icp_ground_truth")
  rows, residuals = [], []
  preset, clouds = _verdict_inputs(dataset, backend, protocol, described)
  for pair, given in zip(progress(pairs, desc="matching"), dataset.pairs):
    row, res = evaluate_pair(pair, described, protocol, dataset.success_criterion, clouds,
                             preset)
    if ground_truth is not None and "estimated_transform" in row:
      # The same estimate against the data set's own ground truth, before the ICP refinement.
      estimate = np.reshape(row["estimated_transform"], (4, 4))
      row.update(rte_given=metrics.translation_error(estimate, given.transform),
                 rre_given=metrics.rotation_error_deg(estimate, given.transform),
                 icp_shift_m=metrics.translation_error(pair.transform, given.transform),
                 icp_shift_deg=metrics.rotation_error_deg(pair.transform, given.transform))
    rows.append(row)
    residuals.append(res)
  scenes = {}
  for scene in dataset.scenes:
    idx = [i for i, r in enumerate(rows) if r["scene"] == scene]
    scenes[scene] = _summary([rows[i] for i in idx], [residuals[i] for i in idx], protocol)
  # A figure a scene cannot have (IR under the published rule without a matched pair, errors
  # without a registered pair) is left out of that scene, or is NaN under `script_means`; the
  # means are over the scenes that have it ("mean_scenes" says how many), except that under
  # `script_means` a NaN scene makes the mean NaN, as the scripts' sum / count prints it.
  keys = ("FMR", "IR", "RR", "RTE_cm", "RRE_deg")
  having = {k: [s[k] for s in scenes.values() if k in s and s[k] == s[k]] for k in keys}
  having = {k: v for k, v in having.items() if v}
  mean = {k: float(np.mean(v)) for k, v in having.items()}
  std = {k: float(np.std(v)) for k, v in having.items()}
  nan_scenes = {k: [name for name, s in scenes.items() if k in s and s[k] != s[k]]
                for k in keys}
  script_nan = {k: v for k, v in nan_scenes.items() if v and protocol.script_means}
  for k in script_nan:
    mean[k] = std[k] = float("nan")
  return {
      "protocol": {**dataclasses.asdict(protocol), **dataset.describe_protocol(),
                   **({} if ground_truth is None else {"ground_truth": ground_truth}),
                   "descriptor": backend.identity,
                   "descriptor_label": backend.label or backend.name,
                   **({} if backend.precision is None else {"precision": backend.precision})},
      "scenes": scenes,
      "mean": mean,
      "std": std,
      "mean_scenes": {k: len(v) for k, v in having.items()},
      # What the table shows beside a NaN mean: the mean over the scenes that have the figure.
      "mean_of_scenes_with_a_value": {k: float(np.mean(having[k])) for k in script_nan
                                      if k in having},
      "overall": _summary(rows, residuals, protocol),
      "pairs": rows,
      "timing": {"describe_s": describe_seconds, "total_s": time.perf_counter() - start,
                 "ransac_s": float(sum(r.get("ransac_s", 0.0) for r in rows)),
                 "estimate_s": float(sum(r.get("estimate_s", 0.0) for r in rows)),
                 "cached_fragments": cache.hits, "fragments": len(described)},
  }


DATASETS = ("3dmatch", "3dmatch_rotated", "3dlomatch", "eth", "kitti", "synthetic",
            "synthetic_lidar")
# `--data_dir` layout and origin of each data set (evaluate.py --help, and the
# missing-folder error).
DATA_LAYOUTS = {
    "3dmatch": "fragments/<scene>/cloud_bin_<i>.ply (or .npz/.pth/.npy), "
               "fragments/<scene>-evaluation/gt.log and gt.info, optionally "
               "intermediate-files-real/<scene>/cloud_bin_<i>.keypts.bin (the keypoint files). "
               "From: the 3DMatch geometric registration benchmark test set (Zeng et al. 2017) "
               "as SpinNet's README distributes it.",
    "3dlomatch": "as 3dmatch, with fragments/<scene>-evaluation-3DLoMatch/ (or "
                 "benchmarks/3DLoMatch/<scene>/) holding gt.log and gt.info. From: the Predator "
                 "(Huang et al. 2021) low-overlap benchmark files.",
    "3dmatch_rotated": "as 3dmatch; every fragment is rotated by a seeded random rotation.",
    "eth": "<scene>/Hokuyo_<i>.ply, <scene>/gt.log, <scene>/01_Keypoints/Hokuyo_<i>_Keypoints.txt "
           "for gazebo_summer, gazebo_winter, wood_autmn, wood_summer. From: the ETH test set "
           "of 3DSmoothNet (Gojcic et al. 2019).",
    "kitti": "sequences/<seq>/velodyne/<frame>.bin, sequences/<seq>/calib.txt, poses/<seq>.txt "
             "(test sequences 08-10). From: the KITTI odometry benchmark (Velodyne scans and "
             "ground-truth poses).",
    "synthetic": "no folder: seeded rooms ray-cast in memory (exact ground truth).",
    "synthetic_lidar": "no folder: seeded street and forest scenes scanned by a simulated 64-beam "
                       "spinning LiDAR, stored in sweep order (exact ground truth).",
}


def make_dataset(name: str, data_dir=None, *, seed: int = 0, scenes=None,
                 synthetic_config=None) -> RegistrationDataset:
  """The data set `evaluate.py --dataset` names, read from `data_dir` (none for the synthetic
  ones; `synthetic_config` sizes them)."""
  from spinnet_jax.datasets.base import RotatedDataset  # pylint: disable=g-import-not-at-top
  if name not in DATASETS:
    raise InputError(f"Unknown dataset {name!r}; choose one of {', '.join(DATASETS)}.")
  if name == "synthetic":
    from spinnet_jax.datasets import synthetic  # pylint: disable=g-import-not-at-top
    return synthetic.SyntheticIndoor(synthetic_config or synthetic.SyntheticConfig(), seed=seed)
  if name == "synthetic_lidar":
    from spinnet_jax.datasets import synthetic_lidar  # pylint: disable=g-import-not-at-top
    return synthetic_lidar.SyntheticLidar(
        synthetic_config or synthetic_lidar.SyntheticLidarConfig(), seed=seed)
  if data_dir is None:
    raise InputError(f"--dataset {name} needs --data_dir, the folder holding the data set. Its "
                     f"layout: {DATA_LAYOUTS[name]}")
  if name in ("3dmatch", "3dmatch_rotated", "3dlomatch"):
    from spinnet_jax.datasets import threedmatch  # pylint: disable=g-import-not-at-top
    base = threedmatch.ThreeDMatch(data_dir, scenes=scenes, seed=seed,
                                   benchmark="3DLoMatch" if name == "3dlomatch" else "3DMatch")
    return RotatedDataset(base, seed=seed) if name == "3dmatch_rotated" else base
  if name == "eth":
    from spinnet_jax.datasets import eth  # pylint: disable=g-import-not-at-top
    return eth.ETH(data_dir, scenes=scenes, seed=seed)
  from spinnet_jax.datasets import kitti  # pylint: disable=g-import-not-at-top
  return kitti.KITTIOdometry(data_dir, seed=seed,
                             **({} if scenes is None else {"sequences": [int(s) for s in scenes]}))
