"""Finite differences against jax.grad of describe w.r.t. the points, on 20 smooth directions.

Searches random one-point directions of a real 3DMatch patch (golden patch 0) until `--wanted`
segments lie inside one smooth piece of the descriptor (tests/gradient_check.py says how) and
prints the relative error of each, with how many directions were tried and why the others were
left out (derivative below float32 noise, a voxel/ball boundary, a ReLU/max-pool kink).

Run:  python benchmarks/gradient_check.py [--wanted 20] [--max_tries 2000]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--wanted", type=int, default=20)
  parser.add_argument("--max_tries", type=int, default=2000)
  parser.add_argument("--patch", type=int, default=0)
  args = parser.parse_args()
  import numpy as np  # pylint: disable=g-import-not-at-top
  from gradient_check import PointGradientCheck  # pylint: disable=g-import-not-at-top
  with np.load(ROOT.parent / "shared/golden/spinnet_3dmatch_golden.npz") as f:
    patch = f["patches"][args.patch]
  start = time.perf_counter()
  check = PointGradientCheck(patch)
  errors, tried, weak, crossings, kinks = [], 0, 0, 0, 0
  seed = 0
  while len(errors) < args.wanted and tried < args.max_tries:
    # One direction at a time (seeds 0, 1, ...), printed as found, so a long search shows progress.
    found = check.search(1, min(100, args.max_tries - tried), seed=seed)
    seed += 1
    errors += found.errors
    tried, weak = tried + found.tried, weak + found.weak
    crossings, kinks = crossings + found.crossings, kinks + found.kinks
    if found.errors:
      print(f"direction {len(errors)}: relative error {found.errors[0]:.4f} "
            f"({tried} tried so far)", flush=True)
  errors = np.asarray(errors)
  print(f"{len(errors)} smooth directions in {tried} tries ({weak} below the noise floor, "
        f"{crossings} crossing a boundary, {kinks} with a kink); "
        f"{time.perf_counter() - start:.0f} s")
  if errors.size:
    print(f"relative error: max {errors.max():.4f}, median {np.median(errors):.4f}, "
          f"under 1e-2: {(errors < 1e-2).sum()} of {errors.size}")
  print(f"load average: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
  main()
