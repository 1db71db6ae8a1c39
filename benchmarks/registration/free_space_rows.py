"""The free-space share of every six-scene row's refined transform, beside the committed rows.

  python benchmarks/registration/free_space_rows.py [--results results/six_scenes] \\
      [--scenes 7-scenes-redkitchen,...] [--runs default:sc2,...]

The verdict reads how well the matches and the clouds agree under a transform; it does not read
whether the transform puts one scan's surfaces in the space the other's sensor sees through
(`spinnet_jax.registration.scene.free_space_share`, what `reconstruct` rejects edges by). This
script measures that share for every pair of the six-scene benchmark, so a verdict that reads it
can be fitted and judged from committed files, as fit_verdict.py does with the rows.

It reads each pair's estimated transform from the committed rows (rows written since they keep
the estimate) or, for older rows, from six_scenes.py's full results (its --out folder), refines
each estimate as `register` does (`refinement.refine`: point to point, in the clouds' centred
frame) and measures the share on the 2.5 cm clouds, each fragment's sensor at its origin (3DMatch
fragments are in the frame of their first camera). Pairs whose registration failed get the share
of the estimate as it is.

Writes benchmarks/evaluation/six_scenes_free_space/<scene>.json.gz (a folder of its own: the
rows' readers take every file in theirs): {"runs": {run key: [share per row, in the order of that
run's committed rows; null for rows without a transform]}, "fingerprints": {run key: the
rows' `fingerprint`, so a reader finds shares of rows that were rewritten since}}. The file is
rewritten after each run and runs already in it are skipped, so the script resumes where
it stopped (ICP and the share take about 0.2 s a pair on the 2-core EPYC VM; redkitchen's runs of
506 pairs took 150-205 s each beside a describing job, and a scene has 18 runs).
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))

# pylint: disable=wrong-import-position
import six_scenes  # noqa: E402

BENCHMARKS = ("3dmatch", "3dlomatch")
RUNS = ("default:sc2", "default:ransac", "published:ransac")
COUNTS = six_scenes.COUNTS


OUT = REPO / "benchmarks" / "evaluation" / "six_scenes_free_space"


def fingerprint(rows: list[dict]) -> str:
  """What ties a run's shares to its rows: each pair's names and errors (six decimals), hashed.
  Rows rewritten from another description give another fingerprint, so stale shares are found."""
  key = [(r.get("source"), r.get("target"), None if r.get("rre") is None else round(r["rre"], 6),
          None if r.get("rte") is None else round(r["rte"], 6)) for r in rows]
  return hashlib.sha256(json.dumps(key).encode()).hexdigest()[:16]


def output_path(out_dir: pathlib.Path, scene: str) -> pathlib.Path:
  return out_dir / f"{scene}.json.gz"


def read(path: pathlib.Path) -> dict:
  if not path.exists():
    return {"runs": {}}
  with gzip.open(path, "rt") as f:
    return json.load(f)


def _write(path: pathlib.Path, data: dict) -> None:
  tmp = path.with_suffix(".tmp")
  with gzip.open(tmp, "wt") as f:
    json.dump(data, f, separators=(",", ":"))
  tmp.replace(path)


def shares_of_run(pairs: list[dict], scene_dir: pathlib.Path) -> list:
  """One share per results row (None where the row has no transform)."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax import keypoints
  from spinnet_jax.descriptor import presets
  from spinnet_jax.registration import refinement, scene as scene_lib
  preset = presets.get_preset("3dmatch")
  voxel = preset.support_radius / 12
  clouds: dict = {}

  def cloud(name):
    if name not in clouds:
      points = np.load(scene_dir / f"{name}.npz")["points"].astype(np.float64)
      down = keypoints.voxel_downsample(points, voxel)
      clouds[name] = (down, scene_lib.SensorView(down, np.zeros(3)))
    return clouds[name]

  out = []
  for row in pairs:
    if row.get("estimated_transform") is None:
      out.append(None)
      continue
    (source, source_view), (target, target_view) = cloud(row["source"]), cloud(row["target"])
    transform = np.asarray(row["estimated_transform"], np.float64).reshape(4, 4)
    if not row.get("failed"):
      transform = refinement.refine(source, target, transform, preset)
    out.append(round(scene_lib.free_space_share(source, target, transform, preset.support_radius,
                                                views=(source_view, target_view)), 6))
  return out


def _pairs(args, committed_run: dict, scene: str, benchmark: str, run: str, count: int) -> list:
  """The run's pairs with their estimates: from the committed rows where they keep them (rows
  written since the estimate column), else from six_scenes.py's full results (--results)."""
  if six_scenes.ESTIMATE in committed_run["columns"]:
    return six_scenes.expand(committed_run)
  if args.results is None:
    raise SystemExit(f"the committed rows of {scene} {six_scenes.run_key(benchmark, run, count)} "
                     "keep no estimates (written before the estimate column): pass --results, "
                     "six_scenes.py's --out folder for that scene.")
  result_file = six_scenes.result_path(args.results / scene, benchmark, run, count)
  if not result_file.exists():
    raise SystemExit(f"{result_file} is missing: run six_scenes.py --out {args.results} "
                     f"--scenes {scene} --num_keypoints {count} first.")
  pairs = json.loads(result_file.read_text())["pairs"]
  if len(pairs) != len(committed_run["rows"]):
    raise SystemExit(f"{result_file} has {len(pairs)} pairs, the committed rows "
                     f"{len(committed_run['rows'])}: not the same run.")
  return pairs


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--results", type=pathlib.Path, default=None,
                      help="six_scenes.py's --out folder (full results with transforms), for "
                           "rows written before the rows kept the estimate")
  parser.add_argument("--rows_dir", type=pathlib.Path, default=six_scenes.ROWS)
  parser.add_argument("--out_dir", type=pathlib.Path, default=OUT)
  parser.add_argument("--data", type=pathlib.Path, default=six_scenes.DATA / "test_2p5cm")
  parser.add_argument("--scenes", default=None, help="comma-separated (default: every scene "
                      "with committed rows)")
  parser.add_argument("--runs", default=",".join(RUNS))
  args = parser.parse_args()
  scenes = (args.scenes.split(",") if args.scenes else
            sorted(p.name[:-len(".json.gz")] for p in args.rows_dir.glob("*.json.gz")))
  args.out_dir.mkdir(parents=True, exist_ok=True)
  for scene in scenes:
    committed = six_scenes.read_rows(six_scenes.rows_path(args.rows_dir, scene))
    path = output_path(args.out_dir, scene)
    data = read(path)
    for run in args.runs.split(","):
      for benchmark in BENCHMARKS:
        for count in COUNTS:
          key = six_scenes.run_key(benchmark, run, count)
          if key in data["runs"] or key not in committed["runs"]:
            continue
          pairs = _pairs(args, committed["runs"][key], scene, benchmark, run, count)
          start = time.time()
          data["runs"][key] = shares_of_run(pairs, args.data / scene)
          data.setdefault("fingerprints", {})[key] = fingerprint(
              six_scenes.expand(committed["runs"][key]))
          _write(path, data)
          print(f"{scene} {key}: {len(pairs)} rows in {time.time() - start:.0f} s", flush=True)


if __name__ == "__main__":
  main()
