"""The published evaluation protocols, run on any `RegistrationDataset` with any descriptor.

`evaluate(dataset, backend, protocol)` describes every fragment once (cached on disk per fragment,
keyed by the descriptor, the points and the keypoints, so a rerun with other thresholds is
matching only), matches each pair by mutual nearest neighbours, and scores it: inlier ratio and
feature matching recall at (tau_1, tau_2), registration by RANSAC on the matches, with the 3DMatch
RMSE criterion (gt.info) or KITTI's RTE/RRE thresholds. The result is one JSON-able dict holding
the protocol, per-pair numbers, per-scene summaries with mean and std over scenes, and FMR curves
over tau_1 and tau_2; `format_table` and `plot_curves` (in `spinnet_jax.report`) turn it into the
paper's table and Figure 4.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import pathlib
import sys
import time
from typing import Callable, Optional

import numpy as np

from spinnet_jax import metrics, registration
from spinnet_jax.datasets import RegistrationDataset, fragment_seed
# The table, JSON and plots of a result live in `report`; re-exported here, where users look.
from spinnet_jax.report import format_table, legend, plot_curves, write_json  # pylint: disable=unused-import

TAU_1_GRID = tuple(np.round(np.arange(0.01, 0.2001, 0.01), 3))
TAU_2_GRID = tuple(np.round(np.arange(0.0, 0.2001, 0.01), 3))


@dataclasses.dataclass(frozen=True)
class Protocol:
  """Everything that decides the numbers; printed before a run and stored in its JSON."""

  num_keypoints: int = 5000
  seed: int = 0
  tau_1: float = metrics.TAU_1
  tau_2: float = metrics.TAU_2
  matching: str = "mutual nearest neighbours in descriptor space"
  register: bool = True
  ransac_distance: float = 0.05
  ransac_iterations: int = 50_000
  rmse_threshold: float = metrics.RMSE_THRESHOLD
  max_rte: float = metrics.KITTI_MAX_RTE
  max_rre: float = metrics.KITTI_MAX_RRE

  def lines(self, dataset: RegistrationDataset, backend: "DescriptorBackend") -> list[str]:
    data = dataset.describe_protocol()
    out = [f"Protocol: {data['dataset']} ({data['num_pairs']} pairs, {len(data['scenes'])} scenes)",
           f"  descriptor: {backend.identity}",
           f"  keypoints: {self.num_keypoints} per fragment; source: {data['keypoint_source']}",
           f"  matching: {self.matching}",
           f"  inlier: ||T p_src - p_tgt|| < tau_1 = {self.tau_1:.3f} m; FMR: IR > tau_2 = "
           f"{self.tau_2:.3f}"]
    if self.register and dataset.success_criterion == "rmse":
      out.append(f"  registration: RANSAC (open3d, {self.ransac_iterations} iterations, "
                 f"{self.ransac_distance:.3f} m) on the matches; success when the gt.info RMSE "
                 f"< {self.rmse_threshold:.2f} m")
    elif self.register and dataset.success_criterion == "rte_rre":
      out.append(f"  registration: RANSAC ({self.ransac_iterations} iterations, "
                 f"{self.ransac_distance:.3f} m); success when RTE < {self.max_rte:g} m and RRE < "
                 f"{self.max_rre:g} deg")
    out.append(f"  seed: {self.seed}")
    return out


@dataclasses.dataclass(frozen=True)
class DescriptorBackend:
  """A named descriptor function `(points, keypoints, seed) -> (K, D)`; `identity` keys the cache."""

  identity: str
  describe: Callable[[np.ndarray, np.ndarray, int], np.ndarray]
  name: str = "spinnet"
  preset: Optional[object] = None
  label: str = ""


def spinnet_backend(model="3dmatch", *, batch_size: Optional[int] = None,
                    preset=None) -> DescriptorBackend:
  """SpinNet descriptors from a preset name, a weights/checkpoint path or a loaded model.

  The model is loaded once here, so fragments do not reload it.
  """
  import spinnet_jax  # pylint: disable=g-import-not-at-top  (the core imports JAX)
  loaded = spinnet_jax.load_pretrained(model, preset=preset)
  identity = f"spinnet:{loaded.source}|{loaded.preset.name}|{_weights_digest(loaded)}"

  def describe(points, keypoints, seed):
    return np.asarray(spinnet_jax.describe(points, keypoints, model=loaded, seed=seed,
                                           batch_size=batch_size))

  return DescriptorBackend(identity=identity, describe=describe, name="spinnet",
                           preset=loaded.preset, label=f"SpinNet ({loaded.preset.name})")


def fpfh_backend(support_radius: float) -> DescriptorBackend:
  """The FPFH baseline (open3d) at the same support radius as SpinNet's preset."""

  def describe(points, keypoints, seed):
    del seed  # FPFH is deterministic
    return registration.fpfh_descriptors(points, keypoints, support_radius=support_radius)

  return DescriptorBackend(identity=f"fpfh:r={support_radius:g}", describe=describe, name="fpfh",
                           label=f"FPFH (r = {support_radius:g} m)")


def _weights_digest(loaded) -> str:
  """A short hash of the network's variables and geometry (a training run's weights change)."""
  import jax  # pylint: disable=g-import-not-at-top
  from flax import nnx  # pylint: disable=g-import-not-at-top
  h = hashlib.sha1(repr(dataclasses.asdict(loaded.preset)).encode())
  for leaf in jax.tree_util.tree_leaves(nnx.state(loaded.network)):
    h.update(np.asarray(leaf).tobytes())
  return h.hexdigest()[:16]


class DescriptorCache:
  """One .npz per fragment under `root`, keyed by descriptor, points, keypoints and seed."""

  def __init__(self, root: Optional[pathlib.Path]):
    self.root = None if root is None else pathlib.Path(root)
    self.hits = 0

  def key(self, backend: DescriptorBackend, points, keypoints, seed: int) -> str:
    h = hashlib.sha1(backend.identity.encode())
    for array in (points, keypoints):
      h.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    h.update(str(seed).encode())
    return h.hexdigest()

  def get_or_compute(self, backend, points, keypoints, seed) -> np.ndarray:
    if self.root is None:
      return backend.describe(points, keypoints, seed)
    path = self.root / backend.name / f"{self.key(backend, points, keypoints, seed)}.npz"
    if path.exists():
      self.hits += 1
      with np.load(path) as f:
        return f["descriptors"]
    descriptors = np.asarray(backend.describe(points, keypoints, seed), dtype=np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, descriptors=descriptors, keypoints=np.asarray(keypoints, np.float32))
    tmp.replace(path)  # atomic: an interrupted run never leaves a half-written entry
    return descriptors


def _progress(iterable, **kwargs):
  if not sys.stderr.isatty():
    return iterable
  from tqdm import tqdm  # pylint: disable=g-import-not-at-top
  return tqdm(iterable, **kwargs)


def describe_fragments(dataset: RegistrationDataset, backend: DescriptorBackend,
                       protocol: Protocol, cache: DescriptorCache) -> dict:
  """{fragment key: (keypoints, descriptors)} for every fragment the pairs use."""
  out = {}
  fragments = dataset.fragments
  for n, key in enumerate(_progress(fragments, desc=f"describing ({backend.name})"), start=1):
    start = time.perf_counter()
    points = dataset.load_points(key)
    keypoints = dataset.keypoints(key, points, protocol.num_keypoints)
    hits = cache.hits
    descriptors = cache.get_or_compute(backend, points, keypoints,
                                       fragment_seed(protocol.seed, key))
    if descriptors.shape[0] != keypoints.shape[0]:
      raise RuntimeError(f"{backend.name} returned {descriptors.shape[0]} descriptors for "
                         f"{keypoints.shape[0]} keypoints of {key}.")
    out[key] = (keypoints, descriptors)
    logging.info("[%d/%d] %s/%s: %d points, %d keypoints, %s in %.1f s", n, len(fragments), *key,
                 len(points), len(keypoints), "cached" if cache.hits > hits else "described",
                 time.perf_counter() - start)
  return out


def evaluate_pair(pair, described: dict, protocol: Protocol,
                  criterion: str) -> tuple[dict, np.ndarray]:
  """Every per-pair number of the protocol, plus the match residuals (for the curves)."""
  (src_kp, src_desc), (tgt_kp, tgt_desc) = described[pair.source_key], described[pair.target_key]
  matches = metrics.mutual_nearest_neighbours(src_desc, tgt_desc)
  residuals = metrics.match_residuals(src_kp, tgt_kp, matches, pair.transform)
  row = {"scene": pair.scene, "source": pair.source, "target": pair.target,
         "overlap": pair.overlap, "num_matches": int(len(matches)),
         "num_inliers": int(np.sum(residuals < protocol.tau_1)),
         "inlier_ratio": metrics.inlier_ratio(residuals, protocol.tau_1)}
  row["matched"] = bool(row["inlier_ratio"] > protocol.tau_2)
  if protocol.register and criterion in ("rmse", "rte_rre"):
    result = registration.ransac_on_correspondences(
        src_kp, tgt_kp, matches, distance_threshold=protocol.ransac_distance,
        max_iterations=protocol.ransac_iterations, seed=protocol.seed)
    estimate = result.transform
    row.update(estimated_transform=estimate.round(8).ravel().tolist(),
               rte=metrics.translation_error(estimate, pair.transform),
               rre=metrics.rotation_error_deg(estimate, pair.transform),
               ransac_fitness=result.fitness)
    if criterion == "rmse" and pair.information is not None:
      frame = pair.information_frame
      rmse = metrics.registration_rmse(estimate @ frame, pair.transform @ frame, pair.information)
      row.update(rmse=rmse, eligible=bool(pair.registration_eligible),
                 registered=bool(rmse < protocol.rmse_threshold))
    elif criterion == "rte_rre":
      row.update(eligible=True, registered=bool(row["rte"] < protocol.max_rte and
                                                row["rre"] < protocol.max_rre))
  return row, residuals


def _summary(rows: list[dict], residuals: list[np.ndarray], protocol: Protocol) -> dict:
  out = {"pairs": len(rows),
         "FMR": metrics.feature_matching_recall([r["inlier_ratio"] for r in rows], protocol.tau_2),
         "IR": float(np.mean([r["inlier_ratio"] for r in rows])),
         "matches": float(np.mean([r["num_matches"] for r in rows]))}
  scored = [r for r in rows if r.get("eligible")]
  if scored:
    out["RR"] = float(np.mean([r["registered"] for r in scored]))
    out["registration_pairs"] = len(scored)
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


def evaluate(dataset: RegistrationDataset, backend: DescriptorBackend, protocol: Protocol, *,
             cache_dir: Optional[pathlib.Path] = None) -> dict:
  """Runs the protocol; returns {"protocol", "scenes", "mean", "std", "overall", "pairs"}."""
  for line in protocol.lines(dataset, backend):
    logging.info("%s", line)
  start = time.perf_counter()
  cache = DescriptorCache(cache_dir)
  described = describe_fragments(dataset, backend, protocol, cache)
  describe_seconds = time.perf_counter() - start
  rows, residuals = [], []
  for pair in _progress(dataset.pairs, desc="matching"):
    row, res = evaluate_pair(pair, described, protocol, dataset.success_criterion)
    rows.append(row)
    residuals.append(res)
  scenes = {}
  for scene in dataset.scenes:
    idx = [i for i, r in enumerate(rows) if r["scene"] == scene]
    scenes[scene] = _summary([rows[i] for i in idx], [residuals[i] for i in idx], protocol)
  numeric = [k for k in ("FMR", "IR", "RR", "RTE_cm", "RRE_deg")
             if all(k in s for s in scenes.values())]
  return {
      "protocol": {**dataclasses.asdict(protocol), **dataset.describe_protocol(),
                   "descriptor": backend.identity,
                   "descriptor_label": backend.label or backend.name},
      "scenes": scenes,
      "mean": {k: float(np.mean([s[k] for s in scenes.values()])) for k in numeric},
      "std": {k: float(np.std([s[k] for s in scenes.values()])) for k in numeric},
      "overall": _summary(rows, residuals, protocol),
      "pairs": rows,
      "timing": {"describe_s": describe_seconds, "total_s": time.perf_counter() - start,
                 "cached_fragments": cache.hits, "fragments": len(described)},
  }


DATASETS = ("3dmatch", "3dmatch_rotated", "3dlomatch", "eth", "kitti", "synthetic")
# `--data_dir` layout and origin of each data set (evaluate.py --help, and the missing-folder error).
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
}


def make_dataset(name: str, data_dir=None, *, seed: int = 0, scenes=None,
                 synthetic_config=None) -> RegistrationDataset:
  """The data set `evaluate.py --dataset` names, read from `data_dir` (none for synthetic)."""
  from spinnet_jax.datasets import RotatedDataset  # pylint: disable=g-import-not-at-top
  if name not in DATASETS:
    raise ValueError(f"Unknown dataset {name!r}; choose one of {', '.join(DATASETS)}.")
  if name == "synthetic":
    from spinnet_jax.datasets import synthetic  # pylint: disable=g-import-not-at-top
    return synthetic.SyntheticIndoor(synthetic_config or synthetic.SyntheticConfig(), seed=seed)
  if data_dir is None:
    raise ValueError(f"--dataset {name} needs --data_dir, the folder holding the data set. Its "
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
