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
import gzip
import json
import logging
import pathlib
import sys
import time
from typing import Optional

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "3dmatch"
ROWS = REPO / "benchmarks" / "evaluation" / "six_scenes"
sys.path.insert(0, str(REPO))

# Registration recall of SpinNet with RANSAC as GeoTransformer's table prints it (3DMatch /
# 3DLoMatch, per number of sampled points), for the table's last rows.
PUBLISHED_RR = {5000: (88.6, 59.8), 2500: (86.6, 54.9), 1000: (85.5, 48.3), 500: (83.5, 39.8),
                250: (70.2, 26.8)}


# The keypoint counts of the committed rows (nested: each a prefix of the next one's keypoints);
# the scripts that read the rows (adaptive.py, free_space_rows.py) take them from here.
COUNTS = (250, 500, 1000)


def result_path(out: pathlib.Path, benchmark: str, run: str, num_keypoints: int) -> pathlib.Path:
  protocol, estimator = run.split(":")
  return out / f"{benchmark}_{protocol}_{estimator}_{num_keypoints}.json"


# What a scene's committed rows keep of each pair (benchmarks/evaluation/six_scenes/<scene>.json.gz)
# besides the verdict's figures ("f." columns) and the estimator's counts ("s." columns).
ROW_FIELDS = ("source", "target", "overlap", "num_matches", "num_inliers", "inlier_ratio",
              "matched", "eligible", "registered", "rmse", "rre", "rte", "refined_rre",
              "refined_rte", "estimate_s", "estimator_fitness", "verdict_probability", "failed")
# The estimator's transform (the results' 4 x 4 `estimated_transform`, kept as its top three rows,
# as the runner wrote them): what free_space_rows.py refines and measures, so the free-space shares
# of a scene need its rows only, not the full results of a run that took hours of describing.
ESTIMATE = "estimated_transform"
SUMMARY_FIELDS = ("pairs", "FMR", "IR", "RR", "registration_pairs", "RTE_cm", "RRE_deg",
                  "matches", "inliers_matched")


def _rounded(value):
  if isinstance(value, (bool, np.bool_)) or value is None or isinstance(value, str):
    return value if not isinstance(value, np.bool_) else bool(value)
  if isinstance(value, (int, np.integer)):
    return int(value)
  value = float(value)
  return value if value != value or value in (0.0,) else float(f"{value:.6g}")


def _estimate(value):
  """A 4 x 4 transform (16 values, row-major) as its top three rows, values unchanged."""
  if value is None:
    return None
  values = [float(v) for v in value]
  if len(values) != 16 or values[12:] != [0.0, 0.0, 0.0, 1.0]:
    raise ValueError(f"{ESTIMATE} must be a rigid 4 x 4 transform (16 values), got {value!r}")
  return values[:12]


def compact(result: dict, scene: str) -> dict:
  """One run's results as the rows file keeps them: the scene's summary and one list per pair."""
  figures = sorted({k for r in result["pairs"] for k in r.get("verdict_figures", {})})
  search = sorted({k for r in result["pairs"] for k in r.get("search", {})})
  columns = list(ROW_FIELDS) + [ESTIMATE] + [f"f.{k}" for k in figures] + [f"s.{k}" for k in search]
  rows = [[_rounded(r.get(k)) for k in ROW_FIELDS] + [_estimate(r.get(ESTIMATE))] +
          [_rounded(r.get("verdict_figures", {}).get(k)) for k in figures] +
          [_rounded(r.get("search", {}).get(k)) for k in search] for r in result["pairs"]]
  summary = result["scenes"][scene]
  return {"summary": {k: _rounded(summary[k]) for k in SUMMARY_FIELDS if k in summary},
          "columns": columns, "rows": rows}


def expand(run: dict) -> list[dict]:
  """The rows of one compacted run as dicts, with "verdict_figures" and "search" rebuilt."""
  out = []
  for values in run["rows"]:
    row, figures, search = {}, {}, {}
    for key, value in zip(run["columns"], values):
      if key.startswith("f."):
        figures[key[2:]] = value
      elif key.startswith("s."):
        search[key[2:]] = value
      elif key == ESTIMATE:
        if value is not None:
          row[key] = list(value) + [0.0, 0.0, 0.0, 1.0]
      elif value is not None:
        row[key] = value
    if row.get("verdict_probability") is not None:
      row["verdict_figures"] = figures
    row["search"] = search
    out.append(row)
  return out


def rows_path(rows_dir: pathlib.Path, scene: str) -> pathlib.Path:
  return rows_dir / f"{scene}.json.gz"


def read_rows(path: pathlib.Path) -> dict:
  with gzip.open(path, "rt") as f:
    return json.load(f)


def write_rows(rows_file: pathlib.Path, scene: str, seed: int, runs: dict) -> None:
  """A scene's rows file, written whole or not at all (compressed with no timestamp, so the same
  rows give the same bytes)."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax import files
  rows_file.parent.mkdir(parents=True, exist_ok=True)
  payload = json.dumps({"scene": scene, "seed": seed, "runs": runs}, separators=(",", ":"))
  with files.atomic_write(rows_file) as f:
    f.write(gzip.compress(payload.encode(), mtime=0))


def merge_rows(paths: list[pathlib.Path], rows_dir: pathlib.Path) -> tuple[pathlib.Path, int]:
  """One scene's rows files written side by side (one process per benchmark, each with its own
  --rows_dir) as the one file of that scene in rows_dir. They must be of one scene and seed; a
  run in several of them must be the same in each. Returns the file and its number of runs."""
  parts = [read_rows(p) for p in paths]
  if len({(d["scene"], d["seed"]) for d in parts}) != 1:
    raise SystemExit("--merge: the files are of different scenes or seeds: " + ", ".join(
        f"{p} ({d['scene']}, seed {d['seed']})" for p, d in zip(paths, parts)))
  runs = {}
  for path, data in zip(paths, parts):
    for key, run in data["runs"].items():
      if key in runs and runs[key] != run:
        raise SystemExit(f"--merge: {key} differs between the files ({path} and an earlier one)")
      runs[key] = run
  rows_file = rows_path(rows_dir, parts[0]["scene"])
  write_rows(rows_file, parts[0]["scene"], parts[0]["seed"], runs)
  return rows_file, len(runs)


def run_key(benchmark: str, run: str, num_keypoints: int) -> str:
  return f"{benchmark}/{run}/{num_keypoints}"


def run_all(args) -> None:
  """Scene by scene: every run at every count into --out/<scene>/ (full results, resumable), then
  the scene's rows file in --rows_dir, written once the scene is complete."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax import files
  from spinnet_jax.evaluation import protocols, runner
  from spinnet_jax.datasets import threedmatch
  layout = threedmatch.layout_from_predator(args.data / "test_2p5cm", args.data / "benchmarks",
                                            args.out / "layout")
  backend = runner.spinnet_backend("3dmatch")
  for scene in _scenes(args):
    wanted = [(b, r, k) for b in args.benchmarks.split(",") for r in args.runs.split(",")
              for k in args.counts]
    rows_file = rows_path(args.rows_dir, scene)
    have = read_rows(rows_file)["runs"] if rows_file.exists() else {}
    if all(run_key(*w) in have for w in wanted) and not args.overwrite:
      print(f"{scene}: {rows_file} holds every run, kept (--overwrite to redo)", flush=True)
      continue
    start_scene = time.perf_counter()
    for benchmark in args.benchmarks.split(","):
      dataset = runner.make_dataset(benchmark, layout, seed=args.seed, scenes=[scene])
      # The largest count first: it describes, the smaller ones read prefixes of its entries.
      for num_keypoints in sorted(args.counts, reverse=True):
        for run in args.runs.split(","):
          path = result_path(args.out / scene, benchmark, run, num_keypoints)
          if run_key(benchmark, run, num_keypoints) in have and not args.overwrite:
            continue
          if path.exists() and not args.overwrite:
            result = json.loads(path.read_text())
          else:
            protocol_name, estimator = run.split(":")
            protocol = protocols.make_protocol(protocol_name, dataset, backend.preset,
                                               num_keypoints=num_keypoints, seed=args.seed,
                                               estimator=estimator)
            start = time.perf_counter()
            result = runner.evaluate(dataset, backend, protocol, cache_dir=args.cache_dir)
            files.write_json(path, result)
            print(f"{scene}/{path.name}: {len(result['pairs'])} pairs in "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
          have[run_key(benchmark, run, num_keypoints)] = compact(result, scene)
    write_rows(rows_file, scene, args.seed, have)
    print(f"{scene}: rows of {len(have)} runs -> {rows_file} "
          f"({time.perf_counter() - start_scene:.0f} s)", flush=True)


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


def _merged(rows_dir: pathlib.Path, benchmark: str, run: str,
            num_keypoints: int) -> Optional[dict]:
  """{"scenes": {scene: summary}, "pairs": [...]} over every scene's rows file holding this run."""
  merged = {"scenes": {}, "pairs": []}
  for path in sorted(rows_dir.glob("*.json.gz")):
    data = read_rows(path)
    found = data["runs"].get(run_key(benchmark, run, num_keypoints))
    if found is None:
      continue
    merged["scenes"][data["scene"]] = found["summary"]
    merged["pairs"] += [{**r, "scene": data["scene"]} for r in expand(found)]
  return merged if merged["scenes"] else None


# SpinNet's registration recall (3DMatch / 3DLoMatch, %) per number of sampled points, on all eight
# 3DMatch test scenes, in MAC's comparison table (zhangxy0517/3D-Registration-with-Maximal-Cliques,
# figures/table.png): with RANSAC and with MAC.
PUBLISHED = {"SpinNet + RANSAC": PUBLISHED_RR,
             "SpinNet + MAC": {5000: (95.3, 72.8), 2500: (95.1, 69.9), 1000: (93.3, 59.2),
                               500: (91.4, 54.8), 250: (81.2, 32.1)}}


def table(rows_dir: pathlib.Path, runs: list[str], num_keypoints: int) -> list[str]:
  """Per scene and run: FMR, IR, RR (%) and the estimator's median seconds per pair."""
  lines = []
  for benchmark in ("3dmatch", "3dlomatch"):
    loaded = {run: m for run in runs
              if (m := _merged(rows_dir, benchmark, run, num_keypoints)) is not None}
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
    for scene in scenes + [f"mean over {len(scenes)} scenes"]:
      whole = scene.startswith("mean over")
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
    for name, figures in PUBLISHED.items():
      if num_keypoints in figures:
        lines.append(f"| {name} (MAC's table, eight scenes) | | | | "
                     f"{figures[num_keypoints][benchmark == '3dlomatch']:.1f} | |")
    lines.append("")
  return lines


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, default=None,
                      help="working folder: the data layout and each run's full results JSON "
                           "(needed except with --merge)")
  parser.add_argument("--rows_dir", type=pathlib.Path, default=ROWS,
                      help="where each finished scene's rows go (<scene>.json.gz; committed)")
  parser.add_argument("--data", type=pathlib.Path, default=DATA,
                      help="folder holding test_2p5cm/ and benchmarks/")
  parser.add_argument("--num_keypoints", default="250",
                      help="keypoints per fragment, comma separated (e.g. 250,500,1000: the "
                           "smaller counts are prefixes of the largest's descriptions)")
  parser.add_argument("--runs", default="default:ransac,default:sc2,published:ransac",
                      help="PROTOCOL:ESTIMATOR, comma separated")
  parser.add_argument("--benchmarks", default="3dmatch,3dlomatch")
  parser.add_argument("--scenes", default=None, help="only these scenes (comma separated)")
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None,
                      help="descriptor cache (default evaluate.py's)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--overwrite", action="store_true", help="redo runs already done")
  parser.add_argument("--table_only", action="store_true", help="print the tables from --rows_dir")
  parser.add_argument("--describe_only", action="store_true",
                      help="describe every fragment into the cache at the largest count, no runs")
  parser.add_argument("--merge", type=pathlib.Path, nargs="+", default=None, metavar="ROWS",
                      help="merge one scene's rows files (e.g. one per benchmark, run side by "
                           "side with their own --rows_dir) into its file in --rows_dir, no runs")
  args = parser.parse_args()
  if args.merge:
    rows_file, num_runs = merge_rows(args.merge, args.rows_dir)
    print(f"{rows_file}: {num_runs} runs")
    return
  if args.out is None:
    parser.error("--out is required (the working folder)")
  args.counts = sorted({int(k) for k in args.num_keypoints.split(",")})
  args.num_keypoints = max(args.counts)
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # an entry point
  if args.describe_only:
    describe_all(args)
    return
  if not args.table_only:
    run_all(args)
  for count in args.counts:
    print("\n".join(table(args.rows_dir, args.runs.split(","), count)))


if __name__ == "__main__":
  main()
