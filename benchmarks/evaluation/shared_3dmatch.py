"""The 3DMatch protocol on the real fragments staged in ../shared/data (62 official pairs).

Lays the 37 staged 2.5 cm fragments out in SpinNet's layout (symbolic links, with the official
gt.log/gt.info restricted to the staged fragments; 34 of them form the pairs) and runs `evaluate.py`
on them, once per requested configuration, writing results JSON and plots under --out. Keypoints are
sampled (--num_keypoints, seeded), as the staged fragments have no keypoint files; the output says
so. Each run is evaluated under every protocol of --protocols (default, published); the later
protocols reuse the first one's cached descriptors, so they cost matching and RANSAC only. A
descriptor may name the network's precision, `spinnet@bfloat16`: its results get their own names
(spinnet_bf16_3dmatch_500.json) and, where the float32 run of the same data set is in the same call,
the two are compared pair by pair at the end (benchmarks/evaluation/precision_fmr.py).

Run:  python benchmarks/evaluation/shared_3dmatch.py --out /tmp/shared_3dmatch \\
          [--runs spinnet:3dmatch,spinnet@bfloat16:3dmatch,fpfh:3dmatch] [--num_keypoints 500] \\
          [--protocols default,published] [--scenes 7-scenes-redkitchen,...]
About 17,000 patches per SpinNet run at 500 keypoints: 20-35 minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "3dmatch"
# Result-name suffix of each precision; float32 keeps the names runs have always had.
_PRECISION_TAGS = {"float32": "", "bfloat16": "_bf16"}


def parse_run(run: str) -> tuple[str, str | None, str]:
  """'spinnet@bfloat16:3dmatch' -> ('spinnet', 'bfloat16', '3dmatch'); no '@': precision None."""
  try:
    descriptor, dataset = run.split(":")
  except ValueError:
    raise SystemExit(f"--runs {run!r}: expected descriptor[@precision]:dataset") from None
  descriptor, _, precision = descriptor.partition("@")
  if precision and (descriptor != "spinnet" or precision not in _PRECISION_TAGS):
    raise SystemExit(f"--runs {run!r}: only spinnet takes a precision, one of "
                     f"{', '.join(_PRECISION_TAGS)}")
  return descriptor, precision or None, dataset


def result_name(descriptor: str, precision: str | None, dataset: str, num_keypoints: int,
                protocol: str) -> str:
  """The results' file stem: spinnet_bf16_3dmatch_500, fpfh_3dmatch_500_published, ..."""
  return (f"{descriptor}{_PRECISION_TAGS[precision or 'float32']}_{dataset}_{num_keypoints}"
          + ("" if protocol == "default" else f"_{protocol}"))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--runs", default="spinnet:3dmatch,fpfh:3dmatch,spinnet:3dmatch_rotated",
                      help="descriptor[@precision]:dataset, comma separated (spinnet@bfloat16: "
                           "the network in bfloat16)")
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
  runs = [parse_run(run) for run in args.runs.split(",")]
  for descriptor, precision, dataset in runs:
    for protocol in args.protocols.split(","):
      name = result_name(descriptor, precision, dataset, args.num_keypoints, protocol)
      command = [sys.executable, str(ROOT / "evaluate.py"), "--dataset", dataset, "--data_dir",
                 str(layout), "--descriptor", descriptor, "--num_keypoints",
                 str(args.num_keypoints), "--seed", str(args.seed), "--protocol", protocol,
                 "--output", str(args.out / f"{name}.json"), "--plots",
                 str(args.out / f"plots_{name}")]
      if precision is not None:
        command += ["--precision", precision]
      if args.cache_dir is not None:
        command += ["--cache_dir", str(args.cache_dir)]
      if args.scenes:
        command += ["--scenes", args.scenes]
      print("+", " ".join(command), flush=True)
      subprocess.run(command, check=True)
  _compare_precisions(runs, args)


def _compare_precisions(runs, args) -> None:
  """float32 against bfloat16 pair by pair, for each data set and protocol that has both."""
  from precision_fmr import compare_files  # pylint: disable=g-import-not-at-top
  spinnet = {(dataset, precision or "float32") for descriptor, precision, dataset in runs
             if descriptor == "spinnet"}
  for dataset in sorted({d for d, _ in spinnet}):
    if not {(dataset, "float32"), (dataset, "bfloat16")} <= spinnet:
      continue
    for protocol in args.protocols.split(","):
      paths = [args.out / (result_name("spinnet", p, dataset, args.num_keypoints, protocol)
                           + ".json") for p in ("float32", "bfloat16")]
      print(f"\nfloat32 against bfloat16, {dataset}, protocol {protocol}:", flush=True)
      print(compare_files(*paths), flush=True)


if __name__ == "__main__":
  main()
