"""The range a correct installation gets on the default synthetic benchmark, over seeds and threads.

Runs the README's `python evaluate.py` (the embedded synthetic rooms, both descriptors) once per
seed of --seeds and thread count of --threads, each in a child process pinned to that many CPUs
(`os.sched_setaffinity`) with `OMP_NUM_THREADS` set to the same number, since open3d's RANSAC is
multi-threaded and its result depends on the thread count. Descriptors are cached per seed in one
folder, so the second thread count of a seed only matches and runs RANSAC. Prints every run's
FMR, IR and RR, then the range per descriptor, written as the `SYNTHETIC_EXPECTED` literal of
`spinnet_jax/evaluation/report.py`.

Run:  python benchmarks/evaluation/synthetic_expected.py --out /tmp/synthetic_expected \\
          [--seeds 0,1,2,3,4] [--threads 1,2]
About 3-6 minutes per seed on 2 cores (describing dominates; the second thread count is cheaper).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
COLUMNS = ("FMR", "IR", "RR")


def run_once(out: pathlib.Path, seed: int, threads: int) -> dict[str, dict[str, float]]:
  """One `evaluate.py --seed S` on `threads` CPUs; {descriptor: {column: percent}}."""
  run_dir = out / f"seed{seed}_threads{threads}"
  env = dict(os.environ, OMP_NUM_THREADS=str(threads))
  cpus = sorted(os.sched_getaffinity(0))[:threads]
  if len(cpus) < threads:
    raise SystemExit(f"--threads {threads}: this process may use only {len(cpus)} CPUs")
  subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--seed", str(seed), "--run_dir",
                  str(run_dir), "--cache_dir", str(out / "descriptor_cache")],
                 check=True, env=env, cwd=ROOT, preexec_fn=lambda: os.sched_setaffinity(0, cpus))
  figures = {}
  for path in sorted(run_dir.glob("results*.json")):
    results = json.loads(path.read_text())
    descriptor = results["protocol"]["descriptor"].split(":")[0]
    figures[descriptor] = {c: 100.0 * results["mean"][c] for c in COLUMNS}
  return figures


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--seeds", default="0,1,2,3,4")
  parser.add_argument("--threads", default="1,2")
  args = parser.parse_args()
  seeds = [int(s) for s in args.seeds.split(",")]
  threads = [int(t) for t in args.threads.split(",")]
  runs = {}
  for seed in seeds:
    for t in threads:
      runs[seed, t] = run_once(args.out, seed, t)
      print(f"seed {seed}, {t} thread(s): " + "; ".join(
          f"{d} " + ", ".join(f"{c} {v:.1f}" for c, v in f.items())
          for d, f in runs[seed, t].items()), flush=True)
  print(f"\nRanges over seeds {seeds} and thread counts {threads}:")
  print("SYNTHETIC_EXPECTED = {")
  for descriptor in sorted({d for figures in runs.values() for d in figures}):
    values = {c: [f[descriptor][c] for f in runs.values() if descriptor in f] for c in COLUMNS}
    ranges = ", ".join(f'"{c}": ({min(v):.1f}, {max(v):.1f})' for c, v in values.items())
    print(f'    "{descriptor}": {{{ranges}}},')
  print("}")


if __name__ == "__main__":
  main()
