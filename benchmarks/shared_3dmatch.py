"""The 3DMatch protocol on the real fragments staged in ../shared/data (62 official pairs).

Lays the 37 staged 2.5 cm fragments out in SpinNet's layout (symbolic links, with the official
gt.log/gt.info restricted to the staged fragments; 34 of them form the pairs) and runs
`evaluate.py` on them, once per requested configuration, writing results JSON and plots under
--out. Keypoints are sampled (--num_keypoints, seeded), as the staged fragments have no keypoint
files; the output says so. Each run is evaluated under every protocol of --protocols (default,
published); the later protocols reuse the first one's cached descriptors, so they cost matching
and RANSAC only.

Run:  python benchmarks/shared_3dmatch.py --out /tmp/shared_3dmatch \\
          [--runs spinnet:3dmatch,fpfh:3dmatch,spinnet:3dmatch_rotated] [--num_keypoints 500] \\
          [--protocols default,published] [--scenes 7-scenes-redkitchen,...]
About 17,000 patches per SpinNet run at 500 keypoints: 20-35 minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "3dmatch"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--runs", default="spinnet:3dmatch,fpfh:3dmatch,spinnet:3dmatch_rotated",
                      help="descriptor:dataset pairs, comma separated")
  parser.add_argument("--num_keypoints", type=int, default=500)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--protocols", default="default",
                      help="evaluate.py --protocol values, comma separated")
  parser.add_argument("--scenes", default=None,
                      help="only these scenes, comma separated (a shorter run)")
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None,
                      help="descriptor cache shared by the protocols (default: evaluate.py's)")
  args = parser.parse_args()
  sys.path.insert(0, str(ROOT))
  from spinnet_jax.datasets import threedmatch  # pylint: disable=g-import-not-at-top
  layout = threedmatch.layout_from_predator(DATA / "fragments_2p5cm", DATA / "benchmarks",
                                            args.out / "layout")
  print(f"Keypoints: {args.num_keypoints} per fragment, sampled at random (seed {args.seed}): "
        "the staged fragments have no keypoint files.", flush=True)
  for run in args.runs.split(","):
    descriptor, dataset = run.split(":")
    for protocol in args.protocols.split(","):
      name = f"{descriptor}_{dataset}_{args.num_keypoints}" + (
          "" if protocol == "default" else f"_{protocol}")
      command = [sys.executable, str(ROOT / "evaluate.py"), "--dataset", dataset, "--data_dir",
                 str(layout), "--descriptor", descriptor, "--num_keypoints",
                 str(args.num_keypoints), "--seed", str(args.seed), "--protocol", protocol,
                 "--output", str(args.out / f"{name}.json"), "--plots",
                 str(args.out / f"plots_{name}")]
      if args.cache_dir is not None:
        command += ["--cache_dir", str(args.cache_dir)]
      if args.scenes:
        command += ["--scenes", args.scenes]
      print("+", " ".join(command), flush=True)
      subprocess.run(command, check=True)


if __name__ == "__main__":
  main()
