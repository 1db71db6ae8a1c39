"""Seconds per pair of the two estimators on cached descriptors: SC2-PCR against RANSAC.

  python benchmarks/registration/estimator_speed.py --out results/six_scenes --cache_dir CACHE \\
      [--scene 7-scenes-redkitchen] [--pairs 100] [--num_keypoints 250]

Takes the first --pairs 3DMatch and 3DLoMatch pairs of one scene from the layout and descriptor
cache benchmarks/evaluation/six_scenes.py filled, and times what `evaluate.py` times per pair under
the default protocol, through `estimation.estimate` as `register` runs it: the correspondences and
SC2-PCR with its runner-up pass (`--estimator sc2`), and RANSAC with the default rules
(`ransac.CURRENT`: 50,000 samples at most, early exit at 0.999) on the mutual matches.
Each estimator runs once on every pair before the timed pass, so compiling is not counted. Prints
the median and mean per benchmark and estimator, with the machine's load.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, required=True,
                      help="benchmarks/evaluation/six_scenes.py's --out (its layout/ is read)")
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None)
  parser.add_argument("--scene", default="7-scenes-redkitchen")
  parser.add_argument("--pairs", type=int, default=100)
  parser.add_argument("--num_keypoints", type=int, default=250)
  args = parser.parse_args()
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import protocols, runner
  from spinnet_jax.errors import RegistrationError
  from spinnet_jax.registration import estimation, metrics
  from spinnet_jax.storage.descriptor_cache import DescriptorCache
  backend = runner.spinnet_backend("3dmatch")
  cache = DescriptorCache(args.cache_dir)
  print(f"load average before: {os.getloadavg()[0]:.2f}")
  for benchmark in ("3dmatch", "3dlomatch"):
    dataset = runner.make_dataset(benchmark, args.out / "layout", scenes=[args.scene])
    dataset.pairs = dataset.pairs[:args.pairs]
    protocol = protocols.make_protocol("default", dataset, backend.preset,
                                       num_keypoints=args.num_keypoints)
    described = runner.describe_fragments(dataset, backend, protocol, cache)

    def run(estimator):
      def one(ks, ds, kt, dt):
        matches = metrics.mutual_nearest_neighbours(ds, dt)
        try:  # what register and the evaluation run (registration/estimation.py)
          return estimation.estimate(estimator, ks, kt, ds, dt, matches,
                                     distance=protocol.ransac_distance, seed=0,
                                     rules=protocol.ransac_rules()).transform
        except RegistrationError:
          return None
      return one

    for name, estimate in (("sc2", run("sc2")), ("ransac", run("ransac"))):
      seconds = []
      for timed in (False, True):
        for pair in dataset.pairs:
          (ks, ds), (kt, dt) = described[pair.source_key], described[pair.target_key]
          start = time.perf_counter()
          estimate(ks, ds, kt, dt)
          if timed:
            seconds.append(time.perf_counter() - start)
      print(f"{benchmark:>9} {name:>6}: {len(seconds)} pairs, median "
            f"{1e3 * np.median(seconds):.1f} ms, mean {1e3 * np.mean(seconds):.1f} ms", flush=True)
  print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
  main()
