"""KITTI golden check: `describe` on the real scan against the published descriptors.

Describes the 48 golden keypoints of `../shared/golden/spinnet_kitti_golden.npz` in the real
Velodyne scan it was cut from (`../shared/data/kitti_lidar_overlapnet_demo/000000.bin`, stored in
sweep order) with the `kitti` preset, and prints the cosine to the published descriptors for the
patches with at least 2048 neighbours (dense: the patch is a 2048-subset, so the scan order
decides which) and for the sparse ones (every neighbour is used, so the order does not matter).
The published KITTI test shuffles the scan once before its first-n ball query; without that
shuffle a dense patch is a wedge of the first 2048 points in sweep order.

Run:  python benchmarks/descriptor/kitti_golden.py [--seeds 0,1,2]
It measures the checkout it lives in (`--root` names another, e.g. an older commit's worktree).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--root", type=pathlib.Path, default=ROOT,
                      help="checkout whose spinnet_jax to measure")
  args = parser.parse_args()
  sys.path.insert(0, str(args.root))
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  with np.load(SHARED / "golden" / "spinnet_kitti_golden.npz") as f:
    golden = f["descriptor"].reshape(-1, 32)
    keypoints = f["patches"][:, -1, :]
    counts = f["num_neighbors"]
  scan = np.fromfile(SHARED / "data" / "kitti_lidar_overlapnet_demo" / "000000.bin",
                     np.float32).reshape(-1, 4)[:, :3]
  golden = golden / np.linalg.norm(golden, axis=1, keepdims=True)
  dense = counts >= 2048
  print(f"spinnet_jax from {spinnet_jax.__file__}")
  print(f"{scan.shape[0]} points, {len(keypoints)} keypoints, {dense.sum()} with >= 2048 "
        "neighbours")
  for seed in (int(s) for s in args.seeds.split(",")):
    desc = spinnet_jax.describe(scan, keypoints, model="kitti", seed=seed)
    cos = np.sum(desc * golden, axis=1)
    print(f"seed {seed}: dense mean cosine {cos[dense].mean():.4f} (min {cos[dense].min():.4f}); "
          f"sparse mean {cos[~dense].mean():.4f} (min {cos[~dense].min():.4f})", flush=True)


if __name__ == "__main__":
  main()
