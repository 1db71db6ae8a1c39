"""SC2-PCR's time and memory per pair at 250, 1,000 and 5,000 keypoints per cloud.

  python benchmarks/registration/sc2_scaling.py [--keypoints 250,1000,5000] [--repeats 5]

The nearest descriptors both ways give between K and 2K correspondences for K keypoints a cloud
(about 1.6K on the six staged 3DMatch scenes); SC2 reads at most `SC2Settings.max_correspondences`
(8,000) of them, the most distinctive by the ratio test. Each row times `sc2.sc2_pcr` on 1.6K
synthetic correspondences (a 3 m room, 10 % inliers of one rigid motion, the rest uniform
outliers; capped at 8,000), with the second pass that finds the runner-up: compile time once,
then the median of --repeats calls; memory is XLA's own account of the compiled program at that
row bucket (`memory_analysis`: arguments, outputs and temporaries of one pass), and the process's
peak resident memory after the row. Prints a markdown table (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import resource
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def problem(m: int, seed: int = 0):
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.datasets.base import random_rotation
  rng = np.random.default_rng(seed)
  source = rng.uniform(-1.5, 1.5, (m, 3))
  rotation = random_rotation(seed + 1)
  target = source @ rotation.T + [0.3, -0.2, 0.1] + rng.normal(0, 0.01, (m, 3))
  outlier = rng.random(m) >= 0.10
  target[outlier] = rng.uniform(-1.5, 1.5, (outlier.sum(), 3))
  return source, target, rotation


def xla_memory_mb(m: int, settings) -> float:
  """Arguments + outputs + temporaries of one compiled pass at m rows' bucket (MB)."""
  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp
  from spinnet_jax.registration import sc2
  size = sc2.bucket(m)
  k1 = min(settings.k1, size)
  rows = jnp.zeros((size, 3), jnp.float32)
  f = jnp.float32
  lowered = sc2._sc2.lower(  # pylint: disable=protected-access
      rows, rows, jnp.int32(m), f(settings.inlier_distance), f(settings.compatibility),
      f(settings.nms_radius), f(settings.seed_ratio), f(math.cos(math.radians(15.0))),
      f(settings.runner_up_distance), f(settings.min_spread),
      num_seeds=max(1, min(size, math.ceil(size * settings.seed_ratio))), k1=k1,
      k2=min(settings.k2, k1), power_iterations=settings.power_iterations,
      refine_iterations=settings.refine_iterations)
  analysis = lowered.compile().memory_analysis()
  if analysis is None:
    return float("nan")
  total = (analysis.argument_size_in_bytes + analysis.output_size_in_bytes +
           analysis.temp_size_in_bytes)
  return total / 2**20


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--keypoints", default="250,1000,5000")
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import sc2
  settings = sc2.SC2Settings()
  print("| keypoints a cloud | correspondences | read (bucket) | compile s | s per pair "
        "(median) | XLA memory MB | peak RSS MB | RRE deg |")
  print("|---|---|---|---|---|---|---|---|")
  for k in (int(v) for v in args.keypoints.split(",")):
    m = int(1.6 * k)
    source, target, rotation = problem(m)
    priority = np.random.default_rng(1).random(m)  # stands in for the ratio test
    start = time.perf_counter()
    found = sc2.sc2_pcr(source, target, settings, priority=priority)
    first = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
      start = time.perf_counter()
      found = sc2.sc2_pcr(source, target, settings, priority=priority)
      times.append(time.perf_counter() - start)
    steady = float(np.median(times))
    read = found.search["num_read"]
    cos = (np.trace(rotation.T @ found.transform[:3, :3]) - 1) / 2
    rre = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"| {k:,} | {m:,} | {read:,} ({sc2.bucket(read):,}) | {max(first - steady, 0):.1f} | "
          f"{steady:.3f} | {xla_memory_mb(read, settings):.0f} | {rss:.0f} | {rre:.2f} |",
          flush=True)


if __name__ == "__main__":
  main()
