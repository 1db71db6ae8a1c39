"""Which correspondences SC2 should keep when there are more than it reads: ratio test, random, or
the first rows (the old cut).

  python benchmarks/registration/sc2_keep_rule.py --out WORK --cache_dir CACHE \\
      [--scenes 7-scenes-redkitchen,...] [--num_keypoints 1000] [--cap 800]

At 5,000 keypoints a cloud the nearest descriptors both ways give up to 10,000 rows and SC2 reads
8,000; describing 5,000 keypoints for every fragment of six scenes is beyond these cores, so the
rules are compared where they can be: at --num_keypoints (default 1,000: up to 2,000 rows) with
SC2 reading only --cap of them (default 800), on every 3DMatch and 3DLoMatch pair of the scenes
whose descriptors benchmarks/evaluation/six_scenes.py cached. Each pair's rows are those
`estimation.estimate` builds (`metrics.nearest_correspondences`, sorted by source index, so the
first rows are the scan's start), and SC2 runs with the same settings under each rule; a pair is
registered when its estimate's RMSE over the gt.info correspondences is below 0.2 m, as the
benchmark's registration recall counts it. Prints RR per rule and benchmark, and with all rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "3dmatch"
sys.path.insert(0, str(REPO))

RULES = ("all rows", "first rows", "random", "ratio test")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, required=True,
                      help="a working folder (the data layout goes to OUT/layout)")
  parser.add_argument("--cache_dir", type=pathlib.Path, required=True)
  parser.add_argument("--scenes", default="7-scenes-redkitchen")
  parser.add_argument("--num_keypoints", type=int, default=1000)
  parser.add_argument("--cap", type=int, default=800)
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
  print(f"| benchmark | pairs | rows per pair (median) | " + " | ".join(
      f"RR {r}" for r in RULES) + " |")
  print("|---|---|---|" + "---|" * len(RULES))
  for benchmark in ("3dmatch", "3dlomatch"):
    registered = {r: [] for r in RULES}
    rows = []
    for scene in args.scenes.split(","):
      dataset = runner.make_dataset(benchmark, layout, scenes=[scene])
      protocol = protocols.make_protocol("default", dataset, backend.preset,
                                         num_keypoints=args.num_keypoints)
      described = runner.describe_fragments(dataset, backend, protocol, cache)
      settings = estimation.sc2_settings(protocol.ransac_distance)
      capped = dataclasses.replace(settings, max_correspondences=args.cap)
      for pair in dataset.pairs:
        if not pair.registration_eligible or pair.information is None:
          continue
        (ks, ds), (kt, dt) = described[pair.source_key], described[pair.target_key]
        frame = frame_lib.centred_frame(ks, kt, ks, kt)
        corres, ratio = metrics.nearest_correspondences(ds, dt, with_ratio=True)
        rows.append(len(corres))
        s, t = frame.source_keypoints[corres[:, 0]], frame.target_keypoints[corres[:, 1]]
        runs = {"all rows": dict(settings=settings),
                "first rows": dict(settings=capped, first=True),
                "random": dict(settings=capped),
                "ratio test": dict(settings=capped, priority=-ratio)}
        for rule, how in runs.items():
          if how.get("first"):
            found = sc2.sc2_pcr(s[:args.cap], t[:args.cap], settings)
          else:
            found = sc2.sc2_pcr(s, t, how["settings"], priority=how.get("priority"))
          estimate = frame.to_user(found.transform)
          info_frame = pair.information_frame
          rmse = metrics.registration_rmse(estimate @ info_frame, pair.transform @ info_frame,
                                           pair.information)
          registered[rule].append(rmse < protocol.rmse_threshold)
    cells = [f"{100 * np.mean(registered[r]):.1f}" for r in RULES]
    print(f"| {benchmark} | {len(registered[RULES[0]])} | {int(np.median(rows))} | " +
          " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
  main()
