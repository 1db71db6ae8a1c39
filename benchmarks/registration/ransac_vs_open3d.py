"""The JAX RANSAC (default protocol's rules) against the installed open3d's on the 62 3DMatch pairs.

Both loops get the same keypoints, descriptors (from the descriptor cache, or described once) and
mutual matches, and the default protocol's settings (3-point samples, R / 6 = 0.05 m, edge-length
0.9 and distance checkers, 50,000 samples, confidence 0.999). Registration recall is the
benchmark's (gt.info RMSE < 0.2 m over the non-consecutive pairs, pooled over pairs and as the
mean over scenes); each loop runs with several seeds (open3d: its global seed, which its OpenMP
threads make only partly reproducible), and the time per pair is printed with the load average.

Run:  python benchmarks/registration/ransac_vs_open3d.py --layout OUT/layout --descriptor fpfh \\
          [--num_keypoints 250] [--seeds 0,1,2] [--cache_dir DIR]
(`OUT/layout` is what benchmarks/evaluation/shared_3dmatch.py lays out.)
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--layout", type=pathlib.Path, required=True)
  parser.add_argument("--descriptor", default="fpfh", choices=("fpfh", "spinnet"))
  parser.add_argument("--num_keypoints", type=int, default=250)
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None)
  args = parser.parse_args()
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import protocols, runner  # pylint: disable=g-import-not-at-top
  from spinnet_jax.storage import descriptor_cache  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import metrics, ransac  # pylint: disable=g-import-not-at-top
  dataset = runner.make_dataset("3dmatch", args.layout)
  backend = (runner.fpfh_backend(0.30) if args.descriptor == "fpfh" else
             runner.spinnet_backend("3dmatch"))
  protocol = protocols.make_protocol("default", dataset, backend.preset,
                                     num_keypoints=args.num_keypoints)
  described = runner.describe_fragments(dataset, backend, protocol,
                                        descriptor_cache.DescriptorCache(args.cache_dir))
  reg = o3d.pipelines.registration
  cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
  inputs = []
  for pair in dataset.pairs:
    (src_kp, src_desc), (tgt_kp, tgt_desc) = described[pair.source_key], described[pair.target_key]
    inputs.append((pair, src_kp, tgt_kp, metrics.mutual_nearest_neighbours(src_desc, tgt_desc)))

  def jax_loop(pair, src_kp, tgt_kp, matches, seed):
    return ransac.ransac(src_kp, tgt_kp, matches, distance=protocol.ransac_distance,
                         rules=protocol.ransac_rules(), seed=seed).transform

  def open3d_loop(pair, src_kp, tgt_kp, matches, seed):
    o3d.utility.random.seed(seed)  # a benchmark script: the process is ours
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(similarity_threshold=0.9),
                reg.CorrespondenceCheckerBasedOnDistance(
                    distance_threshold=protocol.ransac_distance)]
    result = reg.registration_ransac_based_on_correspondence(
        source=cloud(src_kp), target=cloud(tgt_kp),
        corres=o3d.utility.Vector2iVector(matches.astype(np.int32)),
        max_correspondence_distance=protocol.ransac_distance,
        estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=False),
        ransac_n=3, checkers=checkers,
        criteria=reg.RANSACConvergenceCriteria(max_iteration=protocol.ransac_iterations,
                                               confidence=protocol.ransac_confidence))
    return np.asarray(result.transformation)

  jax_loop(*inputs[0], 0)  # compile outside the timing
  print(f"{args.descriptor}, {len(inputs)} pairs, {args.num_keypoints} keypoints; load average "
        f"{open('/proc/loadavg').read().split()[:3]}", flush=True)
  for name, loop in (("jax", jax_loop), ("open3d " + o3d.__version__, open3d_loop)):
    for seed in (int(s) for s in args.seeds.split(",")):
      start = time.perf_counter()
      scenes: dict = {}
      for pair, *rest in inputs:
        if pair.information is None or not pair.registration_eligible:
          continue
        estimate = loop(pair, *rest, seed)
        rmse = metrics.registration_rmse(estimate, pair.transform, pair.information)
        scenes.setdefault(pair.scene, []).append(rmse < protocol.rmse_threshold)
      seconds = (time.perf_counter() - start) / sum(len(v) for v in scenes.values())
      pooled = np.mean([x for v in scenes.values() for x in v])
      print(f"{name}, seed {seed}: RR {100 * np.mean([np.mean(v) for v in scenes.values()]):.1f} "
            f"% (mean over scenes), {100 * pooled:.1f} % pooled; {1000 * seconds:.0f} ms per pair; "
            f"load {open('/proc/loadavg').read().split()[0]}", flush=True)


if __name__ == "__main__":
  main()
