"""Finite differences against jax.grad of describe w.r.t. the points, on many random directions.

Draws random one-point directions of a real 3DMatch patch (golden patch 0), each over a segment
that crosses no voxel-ball or support-ball surface and has no ReLU/max-pool kink, and compares the
finite-difference slope with jax.grad at the segment's centre (tests/gradient_check.py says
how). Prints the relative error of each direction, and how many were drawn and why the others
were left out.

Run:  python benchmarks/descriptor/gradient_check.py [--model 3dmatch|kitti] [--wanted 100]
          [--seed 0] [--patch 0] [--min_change 2e-4] [--max_eps M] [--max_kink 2e-3]
          [--num_samples 11] [--coarse]
The CI tests' settings (on the coarse grid, tests/gradient_check.py's COARSE): --coarse
          --model kitti --wanted 20 --max_eps 4e-4 --min_change 5e-5 --max_kink 5e-3; and
          --coarse --model 3dmatch --wanted 5 --max_eps 2e-4 --min_change 1e-4 --candidates 16.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--wanted", type=int, default=20)
  parser.add_argument("--max_tries", type=int, default=5000)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--patch", type=int, default=0)
  parser.add_argument("--model", choices=("3dmatch", "kitti"), default="3dmatch",
                      help="the released model and its golden patches")
  parser.add_argument("--min_change", type=float, default=2e-4)
  parser.add_argument("--max_eps", type=float, default=None,
                      help="half-length cap (m); default 2e-4 of the support radius")
  parser.add_argument("--max_kink", type=float, default=2e-3)
  parser.add_argument("--num_samples", type=int, default=11)
  parser.add_argument("--candidates", type=int, default=32,
                      help="directions move one of this many points of largest gradient")
  parser.add_argument("--coarse", action="store_true",
                      help="the released weights on the CI tests' coarser grid (12 x 16 voxels "
                           "of 8 points, 512 points a patch) instead of the model's own")
  args = parser.parse_args()
  import numpy as np  # pylint: disable=g-import-not-at-top
  from gradient_check import COARSE, PointGradientCheck  # pylint: disable=g-import-not-at-top
  with np.load(ROOT.parent / f"shared/golden/spinnet_{args.model}_golden.npz") as f:
    patch = f["patches"][args.patch]
  start = time.perf_counter()
  check = PointGradientCheck(patch, args.model, geometry=COARSE if args.coarse else None)
  setup = time.perf_counter() - start
  grid = check.preset
  print(f"{args.model} weights on {grid.elevation_rings} x {grid.azimuth_sectors} voxels of "
        f"{grid.points_per_voxel} points, {grid.points_per_patch} points a patch", flush=True)
  found = check.search(args.wanted, args.max_tries, seed=args.seed, min_change=args.min_change,
                       max_eps=args.max_eps, max_kink=args.max_kink, num_samples=args.num_samples,
                       candidates=args.candidates,
                       progress=lambda f: print(f"  {len(f.segments)} compared, {f.tried} drawn, "
                                                f"{time.perf_counter() - start:.0f} s", flush=True))
  seconds = time.perf_counter() - start
  print(f"{'point':>6} {'eps m':>8} {'margin m':>9} {'fd slope':>10} {'jax.grad':>10} "
        f"{'forward':>10} {'rel err':>8}")
  for s in found.segments:
    print(f"{s.point:6d} {s.eps:8.1e} {s.margin:9.1e} {s.numeric:10.4f} {s.analytic:10.4f} "
          f"{s.forward:10.4f} {s.error:8.4f}")
  errors = found.errors
  print(f"{len(errors)} directions compared of {found.tried} drawn; left out: {found.frame} "
        f"turning the frame would carry another point across a surface, {found.weak} below "
        f"the float32 noise floor, {found.crossings} with a structure change all the same, "
        f"{found.kinks} with a kink over {args.max_kink:g}; {seconds:.0f} s ({setup:.0f} s of it "
        f"loading, compiling and measuring surfaces)")
  if errors.size:
    print(f"relative error of the finite difference vs jax.grad: max {errors.max():.4f}, "
          f"median {np.median(errors):.4f}, under 1e-2: {(errors < 1e-2).sum()} of {errors.size}")
  print(f"load average: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
  main()
