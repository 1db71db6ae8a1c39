"""Does SC2 gain from more correspondences of the same descriptors? The k nearest both ways.

  python benchmarks/registration/sc2_correspondences.py --out WORK --cache_dir CACHE \\
      [--scenes 7-scenes-redkitchen] [--num_keypoints 250] [--k 1,2,3]

SC2 reads the nearest descriptors both ways (k = 1: each source keypoint's nearest target and
each target keypoint's nearest source). With few keypoints a true match is often the second or
third nearest; this compares k = 1, 2, 3 (the rows of each direction's k nearest, each pair once,
the most distinctive first by the ratio of its distance to the (k+1)-th) on every 3DMatch and
3DLoMatch pair of the scenes whose descriptors benchmarks/evaluation/six_scenes.py cached, at the
same SC2 settings. Registered: the estimate's RMSE over the gt.info correspondences below 0.2 m.
Prints RR (pooled over pairs), rows per pair and seconds per pair (issue 36's cheaper rounds).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "3dmatch"
sys.path.insert(0, str(REPO))


def k_nearest_both_ways(source: np.ndarray, target: np.ndarray, k: int):
  """(rows (M, 2), priority (M,)): each direction's k nearest, each pair once; priority is minus
  the row's distance over the (k+1)-th nearest's (lower ratio first)."""
  d2 = np.maximum(np.sum(source ** 2, 1)[:, None] + np.sum(target ** 2, 1)[None] -
                  2 * source @ target.T, 0.0)
  rows, ratios = [], []
  for side, matrix in ((0, d2), (1, d2.T)):
    order = np.argsort(matrix, axis=1)[:, :k + 1]
    dist = np.sqrt(np.take_along_axis(matrix, order, axis=1))
    for j in range(k):
      pair = np.stack([np.arange(len(matrix)), order[:, j]], axis=1)
      rows.append(pair if side == 0 else pair[:, ::-1])
      ratios.append(dist[:, j] / np.maximum(dist[:, k], 1e-12))
  rows, ratios = np.concatenate(rows), np.concatenate(ratios)
  unique, inverse = np.unique(rows, axis=0, return_inverse=True)
  best = np.ones(len(unique))
  np.minimum.at(best, inverse.reshape(-1), ratios)
  return unique, -best


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--cache_dir", type=pathlib.Path, required=True)
  parser.add_argument("--scenes", default="7-scenes-redkitchen")
  parser.add_argument("--num_keypoints", type=int, default=250)
  parser.add_argument("--k", default="1,2,3")
  args = parser.parse_args()
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.datasets import threedmatch
  from spinnet_jax.evaluation import protocols, runner
  from spinnet_jax.registration import estimation, frame as frame_lib, metrics, sc2
  from spinnet_jax.storage.descriptor_cache import DescriptorCache
  layout = threedmatch.layout_from_predator(DATA / "test_2p5cm", DATA / "benchmarks",
                                            args.out / "layout")
  backend = runner.spinnet_backend("3dmatch")
  cache = DescriptorCache(args.cache_dir)
  ks = [int(v) for v in args.k.split(",")]
  print("| benchmark | pairs | " + " | ".join(f"RR k={k}" for k in ks) + " | " +
        " | ".join(f"rows k={k}" for k in ks) + " | " + " | ".join(f"s/pair k={k}" for k in ks) +
        " |")
  print("|---|---|" + "---|" * (3 * len(ks)))
  for benchmark in ("3dmatch", "3dlomatch"):
    hits = {k: [] for k in ks}
    rows = {k: [] for k in ks}
    seconds = {k: [] for k in ks}
    for scene in args.scenes.split(","):
      dataset = runner.make_dataset(benchmark, layout, scenes=[scene])
      protocol = protocols.make_protocol("default", dataset, backend.preset,
                                         num_keypoints=args.num_keypoints)
      described = runner.describe_fragments(dataset, backend, protocol, cache)
      settings = estimation.sc2_settings(protocol.ransac_distance)
      for pair in dataset.pairs:
        if not pair.registration_eligible or pair.information is None:
          continue
        (ks_, ds), (kt, dt) = described[pair.source_key], described[pair.target_key]
        frame = frame_lib.centred_frame(ks_, kt, ks_, kt)
        for k in ks:
          start = time.perf_counter()
          if k == 1:  # what estimation.estimate reads
            corres, ratio = metrics.nearest_correspondences(ds, dt, with_ratio=True)
            priority = -ratio
          else:
            corres, priority = k_nearest_both_ways(np.asarray(ds, np.float64),
                                                   np.asarray(dt, np.float64), k)
          found = sc2.sc2_pcr(frame.source_keypoints[corres[:, 0]],
                              frame.target_keypoints[corres[:, 1]], settings, priority=priority)
          seconds[k].append(time.perf_counter() - start)
          rows[k].append(len(corres))
          estimate = frame.to_user(found.transform)
          info = pair.information_frame
          hits[k].append(metrics.registration_rmse(estimate @ info, pair.transform @ info,
                                                   pair.information) < protocol.rmse_threshold)
    print(f"| {benchmark} | {len(hits[ks[0]])} | " +
          " | ".join(f"{100 * np.mean(hits[k]):.1f}" for k in ks) + " | " +
          " | ".join(f"{int(np.median(rows[k]))}" for k in ks) + " | " +
          " | ".join(f"{np.median(seconds[k]):.3f}" for k in ks) + " |", flush=True)


if __name__ == "__main__":
  main()
