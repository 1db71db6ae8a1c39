"""`spinnet_jax.describe` on a whole real 3DMatch fragment: time and peak memory.

Run:  python benchmarks/descriptor/describe_fragment.py [--num_keypoints 5000] [--fragment PATH]
Default fragment: ../shared/data/3dmatch/fullres/7-scenes-redkitchen/cloud_bin_0.ply (258,342
points) with its 5,000 benchmark keypoints. Prints points, keypoints, seconds, patches/s and the
process's peak resident memory.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import time

import numpy as np

import spinnet_jax
from spinnet_jax import io

ROOT = pathlib.Path(__file__).resolve().parents[2]
KITCHEN = ROOT.parent / "shared/data/3dmatch/fullres/7-scenes-redkitchen"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--fragment", default=str(KITCHEN / "cloud_bin_0.ply"))
  parser.add_argument("--keypoints", default=str(
      KITCHEN / "keypoints/cloud_bin_0Keypoints_yoho_5000.txt"),
                      help="file of row indices; random rows when missing")
  parser.add_argument("--num_keypoints", type=int, default=5000)
  parser.add_argument("--model", default="3dmatch")
  args = parser.parse_args()
  cloud = io.read_point_cloud(args.fragment)
  path = pathlib.Path(args.keypoints)
  if path.exists():
    rows = np.loadtxt(path, dtype=np.int64)[:args.num_keypoints]
  else:
    rows = np.random.default_rng(0).choice(cloud.shape[0], args.num_keypoints, replace=False)
  model = spinnet_jax.load_pretrained(args.model)
  start = time.perf_counter()
  out = spinnet_jax.describe(cloud, cloud[rows], model=model)
  seconds = time.perf_counter() - start
  peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
  print(f"{cloud.shape[0]} points, {rows.size} keypoints: {seconds:.1f} s "
        f"({rows.size / seconds:.2f} patches/s), descriptors {out.shape}, finite "
        f"{bool(np.isfinite(out).all())}, peak RSS {peak:.2f} GB")


if __name__ == "__main__":
  main()
