"""The whole 3DMatch and 3DLoMatch benchmark of the six staged test scenes, per estimator.

  python benchmarks/evaluation/six_scenes.py --out results/six_scenes --num_keypoints 250 \\
      [--runs default:ransac,default:sc2,published:ransac] [--benchmarks 3dmatch,3dlomatch] \\
      [--scenes 7-scenes-redkitchen,...] [--cache_dir CACHE] [--table_only]

Lays `../shared/data/3dmatch/test_2p5cm/` (every fragment of six test scenes: 1,492 3DMatch and
1,660 3DLoMatch pairs with `../shared/data/3dmatch/benchmarks/`) out in SpinNet's layout, and runs
`spinnet_jax.evaluation.runner.evaluate` (what `evaluate.py` runs) once per scene, benchmark and run
(PROTOCOL:ESTIMATOR), each fragment described once into the descriptor cache (250 seeded random
keypoints per fragment: about 70 minutes on 2 CPU cores; the later runs are cache hits). Each run's
results JSON (every pair's row, with its verdict figures) goes to
--out/<scene>/<benchmark>_<protocol>_<estimator>_<K>.json, and the table printed at the end (per
scene: FMR, IR, RR, median seconds per pair of the estimator) is built from those files, so
--table_only reprints it without registering. benchmarks/registration/fit_verdict.py --rows refits
the verdict on the same files.
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys
import time
from typing import Optional

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "3dmatch"
sys.path.insert(0, str(REPO))

# Registration recall of SpinNet with RANSAC as GeoTransformer's table prints it (3DMatch /
# 3DLoMatch, per number of sampled points), for the table's last rows.
PUBLISHED_RR = {5000: (88.6, 59.8), 2500: (86.6, 54.9), 1000: (85.5, 48.3), 500: (83.5, 39.8),
                250: (70.2, 26.8)}


def result_path(out: pathlib.Path, benchmark: str, run: str, num_keypoints: int) -> pathlib.Path:
  protocol, estimator = run.split(":")
  return out / f"{benchmark}_{protocol}_{estimator}_{num_keypoints}.json"


def run_all(args) -> None:
  """Each scene into --out/<scene>/, so a run can stop and go on, and scenes run as their
  fragments' descriptors are ready."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import protocols, runner
  from spinnet_jax.datasets import threedmatch
  layout = threedmatch.layout_from_predator(args.data / "test_2p5cm", args.data / "benchmarks",
                                            args.out / "layout")
  backend = runner.spinnet_backend("3dmatch")
  for scene in _scenes(args):
    for benchmark in args.benchmarks.split(","):
      dataset = runner.make_dataset(benchmark, layout, seed=args.seed, scenes=[scene])
      for run in args.runs.split(","):
        path = result_path(args.out / scene, benchmark, run, args.num_keypoints)
        if path.exists() and not args.overwrite:
          print(f"{scene}/{path.name}: exists, kept (--overwrite to redo)", flush=True)
          continue
        protocol_name, estimator = run.split(":")
        protocol = protocols.make_protocol(protocol_name, dataset, backend.preset,
                                           num_keypoints=args.num_keypoints, seed=args.seed,
                                           estimator=estimator)
        start = time.perf_counter()
        result = runner.evaluate(dataset, backend, protocol, cache_dir=args.cache_dir)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result))
        print(f"{scene}/{path.name}: {len(result['pairs'])} pairs in "
              f"{time.perf_counter() - start:.0f} s", flush=True)


def describe_all(args) -> None:
  """Describes every fragment of each scene (both benchmarks' pairs) into the descriptor cache at
  --num_keypoints, scene by scene, so the runs at that count and any smaller one (prefixes of
  the same keypoint order) are matching only. Resumable: described fragments are cache hits."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import protocols, runner
  from spinnet_jax.datasets import threedmatch
  from spinnet_jax.storage.descriptor_cache import DescriptorCache
  layout = threedmatch.layout_from_predator(args.data / "test_2p5cm", args.data / "benchmarks",
                                            args.out / "layout")
  backend = runner.spinnet_backend("3dmatch")
  cache = DescriptorCache(args.cache_dir)
  for scene in _scenes(args):
    start, described = time.perf_counter(), cache.described
    for benchmark in args.benchmarks.split(","):
      dataset = runner.make_dataset(benchmark, layout, seed=args.seed, scenes=[scene])
      protocol = protocols.make_protocol("default", dataset, backend.preset,
                                         num_keypoints=args.num_keypoints, seed=args.seed)
      runner.describe_fragments(dataset, backend, protocol, cache)
    print(f"{scene}: described {cache.described - described} patches in "
          f"{time.perf_counter() - start:.0f} s", flush=True)


def _scenes(args) -> list[str]:
  return args.scenes.split(",") if args.scenes else sorted(
      p.name for p in (args.data / "test_2p5cm").iterdir() if p.is_dir())


def _merged(out: pathlib.Path, benchmark: str, run: str, num_keypoints: int) -> Optional[dict]:
  """{"scenes": {scene: summary}, "pairs": [...]} over every scene folder holding this run."""
  files = sorted(out.glob(f"*/{result_path(out, benchmark, run, num_keypoints).name}"))
  if not files:
    return None
  merged = {"scenes": {}, "pairs": []}
  for path in files:
    result = json.loads(path.read_text())
    merged["scenes"].update(result["scenes"])
    merged["pairs"] += result["pairs"]
  return merged


def table(out: pathlib.Path, runs: list[str], num_keypoints: int) -> list[str]:
  """Per scene and run: FMR, IR, RR (%) and the estimator's median seconds per pair."""
  lines = []
  for benchmark in ("3dmatch", "3dlomatch"):
    loaded = {run: m for run in runs
              if (m := _merged(out, benchmark, run, num_keypoints)) is not None}
    if not loaded:
      continue
    lines += [f"{benchmark}, {num_keypoints} keypoints per fragment (FMR and IR: default "
              "protocol)", "",
              "| scene | pairs | FMR | IR | " + " | ".join(f"RR {r}" for r in loaded) + " | " +
              " | ".join(f"s/pair {r}" for r in loaded) + " |",
              "|" + "---|" * (4 + 2 * len(loaded))]
    default = next((v for r, v in loaded.items() if r.startswith("default")),
                   next(iter(loaded.values())))
    scenes = sorted(default["scenes"])
    mean = lambda key, v: float(np.mean([v["scenes"][s].get(key, np.nan)  # noqa: E731
                                         for s in scenes if s in v["scenes"]]))
    for scene in scenes + ["mean over scenes"]:
      whole = scene == "mean over scenes"
      s = None if whole else default["scenes"][scene]
      pairs = sum(v["pairs"] for v in default["scenes"].values()) if whole else s["pairs"]
      fmr = mean("FMR", default) if whole else s["FMR"]
      ir = mean("IR", default) if whole else s.get("IR", float("nan"))
      cells = [scene, str(pairs), f"{100 * fmr:.1f}", f"{100 * ir:.1f}"]
      for v in loaded.values():
        rr = mean("RR", v) if whole else v["scenes"].get(scene, {}).get("RR", float("nan"))
        cells.append(f"{100 * rr:.1f}")
      for v in loaded.values():
        seconds = [r["estimate_s"] for r in v["pairs"] if "estimate_s" in r and
                   (whole or r["scene"] == scene)]
        cells.append(f"{np.median(seconds):.3f}" if seconds else "-")
      lines.append("| " + " | ".join(cells) + " |")
    published = PUBLISHED_RR.get(num_keypoints)
    if published:
      lines.append(f"| published SpinNet + RANSAC (GeoTransformer's table) | | | | "
                   f"{published[benchmark == '3dlomatch']:.1f} | |")
    lines.append("")
  return lines


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--data", type=pathlib.Path, default=DATA,
                      help="folder holding test_2p5cm/ and benchmarks/")
  parser.add_argument("--num_keypoints", type=int, default=250)
  parser.add_argument("--runs", default="default:ransac,default:sc2,published:ransac",
                      help="PROTOCOL:ESTIMATOR, comma separated")
  parser.add_argument("--benchmarks", default="3dmatch,3dlomatch")
  parser.add_argument("--scenes", default=None, help="only these scenes (comma separated)")
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None,
                      help="descriptor cache (default evaluate.py's)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--overwrite", action="store_true", help="redo runs whose JSON exists")
  parser.add_argument("--table_only", action="store_true", help="print the table from --out")
  parser.add_argument("--describe_only", action="store_true",
                      help="describe every fragment into the cache at --num_keypoints, no runs")
  args = parser.parse_args()
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # an entry point
  if args.describe_only:
    describe_all(args)
    return
  if not args.table_only:
    run_all(args)
  print("\n".join(table(args.out, args.runs.split(","), args.num_keypoints)))


if __name__ == "__main__":
  main()
