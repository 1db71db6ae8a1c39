"""`spinnet-register --pairs` on 10 shared 3DMatch pairs against 10 single `spinnet-register` runs.

  nice -n 5 python benchmarks/registration/register_many_speed.py [--shared ../shared]
      [--keypoints random:100]

The first 10 3DMatch pairs of 7-scenes-redkitchen among the staged 2.5 cm fragments (6 clouds)
are registered once as one `--pairs` run, in which each cloud is described once, and once as 10
separate commands, which describe 20 clouds and start Python, JAX and the compiled programs 10
times. No descriptor cache on either side. Prints both wall times, how many clouds the `--pairs`
run described (from its log), and each pair's verdict. Record the load average beside them.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[2]


def _command(*args):
  env = dict(os.environ, PYTHONPATH=str(REPO))
  start = time.perf_counter()
  result = subprocess.run([sys.executable, "-m", "spinnet_jax.cli.register", *map(str, args)],
                          env=env, capture_output=True, text=True, timeout=7200)
  return result, time.perf_counter() - start


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--shared", default=str(REPO.parent / "shared"))
  parser.add_argument("--keypoints", default="random:100")
  parser.add_argument("--pairs", type=int, default=10)
  args = parser.parse_args()
  folder = pathlib.Path(args.shared) / "data/3dmatch/fragments_2p5cm"
  scene = "7-scenes-redkitchen"
  pairs = [line.split()[2:4] for line in (folder / "gt_pairs.txt").open()
           if line.startswith(f"3DMatch {scene} ")][:args.pairs]
  work = pathlib.Path(tempfile.mkdtemp(prefix="register_many_"))
  (work / "pairs.txt").write_text("".join(
      f"{folder / scene / s}.npz {folder / scene / t}.npz\n" for s, t in pairs))
  print(f"{len(pairs)} pairs over {len({p for pair in pairs for p in pair})} clouds; keypoints "
        f"{args.keypoints}; load average before: {open('/proc/loadavg').read().split()[:3]}")
  many, many_s = _command("--pairs", work / "pairs.txt", "--keypoints", args.keypoints,
                          "--table", work / "table.csv")
  described = [line for line in many.stderr.splitlines() if "Described " in line]
  print(f"--pairs: {many_s:.1f} s, exit {many.returncode}, {len(described)} clouds described "
        f"(each once)")
  print("\n".join(line for line in many.stdout.splitlines() if "->" in line or "pairs" in line))
  single_s = 0.0
  for s, t in pairs:
    one, seconds = _command(folder / scene / f"{s}.npz", folder / scene / f"{t}.npz",
                            "--keypoints", args.keypoints)
    single_s += seconds
    verdict = [line for line in one.stdout.splitlines() if line.startswith("verdict")]
    print(f"  single {s} -> {t}: {seconds:.1f} s, exit {one.returncode}: "
          f"{verdict[0] if verdict else one.stderr.strip().splitlines()[-1:]}")
  print(f"10 single runs: {single_s:.1f} s in all; --pairs: {many_s:.1f} s "
        f"({single_s / many_s:.2f}x); load average after: "
        f"{open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
  main()
