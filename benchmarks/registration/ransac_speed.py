"""Time per pair of the JAX RANSAC (spinnet_jax.registration.ransac) against open3d's, on
3DMatch-like inputs.

Synthetic pairs shaped like the 62-pair benchmark at 250 keypoints: 250 keypoints per side, M
mutual matches of which a share are inliers (the rest random), 0.05 m threshold. Each rule set
runs on the same pairs after one warm-up call (compilation is once per shape and is reported
apart); open3d's loop (today's, the default protocol's settings) runs on the same matches.

Run:  python benchmarks/registration/ransac_speed.py [--pairs 10] [--matches 80] [--inliers 0.1,0.5]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))


def make_pair(rng, num_keypoints: int, num_matches: int, inlier_share: float):
  from spinnet_jax.datasets.base import random_rotation  # pylint: disable=g-import-not-at-top
  source = rng.uniform(-1.5, 1.5, (num_keypoints, 3))
  rotation = random_rotation(int(rng.integers(1 << 30)))
  target = source @ rotation.T + rng.uniform(-1, 1, 3) + rng.normal(0, 0.01, source.shape)
  rows = rng.choice(num_keypoints, num_matches, replace=False)
  cols = rows.copy()
  wrong = rng.random(num_matches) >= inlier_share
  cols[wrong] = rng.integers(0, num_keypoints, wrong.sum())
  return source, target, np.stack([rows, cols], 1)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--pairs", type=int, default=10)
  parser.add_argument("--keypoints", type=int, default=250)
  parser.add_argument("--matches", type=int, default=80)
  parser.add_argument("--inliers", default="0.05,0.3")
  args = parser.parse_args()
  from spinnet_jax.registration import ransac  # pylint: disable=g-import-not-at-top
  print(f"load average: {open('/proc/loadavg').read().split()[:3]}")
  rules = {"published 3DMatch (1,000 samples, correspondence score)":
           ransac.PUBLISHED_CORRESPONDENCE,
           "default (50,000 samples, checkers, confidence 0.999)": ransac.CURRENT}
  for share in (float(s) for s in args.inliers.split(",")):
    rng = np.random.default_rng(0)
    pairs = [make_pair(rng, args.keypoints, args.matches, share) for _ in range(args.pairs)]
    for name, rule in rules.items():
      start = time.perf_counter()
      ransac.ransac(*pairs[0], distance=0.05, rules=rule, seed=0)
      first = time.perf_counter() - start
      start = time.perf_counter()
      samples = [ransac.ransac(*p, distance=0.05, rules=rule, seed=0).search["num_samples"]
                 for p in pairs]
      per_pair = (time.perf_counter() - start) / len(pairs)
      print(f"inliers {share:.2f}, JAX {name}: {1000 * per_pair:.0f} ms per pair "
            f"({np.mean(samples):.0f} samples on average; first call {first:.1f} s)", flush=True)
    try:
      import open3d as o3d  # pylint: disable=g-import-not-at-top
    except ImportError:
      continue
    reg = o3d.pipelines.registration
    cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
    start = time.perf_counter()
    for source, target, matches in pairs:
      reg.registration_ransac_based_on_correspondence(
          source=cloud(source), target=cloud(target),
          corres=o3d.utility.Vector2iVector(matches.astype(np.int32)),
          max_correspondence_distance=0.05,
          estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=False),
          ransac_n=3, checkers=[reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                                reg.CorrespondenceCheckerBasedOnDistance(0.05)],
          criteria=reg.RANSACConvergenceCriteria(max_iteration=50_000, confidence=0.999))
    per_pair = (time.perf_counter() - start) / len(pairs)
    print(f"inliers {share:.2f}, open3d {o3d.__version__} default settings: "
          f"{1000 * per_pair:.0f} ms per pair", flush=True)
  print(f"load average: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
  main()
