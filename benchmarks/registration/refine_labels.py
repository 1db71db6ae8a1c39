"""Adds the refined transform's errors (`refined_rre`, `refined_rte`) to existing results rows.

  python benchmarks/registration/refine_labels.py --rows 'results/six_scenes/*/*_250.json'

The verdict's probability is about the transform `spinnet_jax.register` returns: the estimate
refined by ICP (`spinnet_jax.registration.verdict.refine`). `spinnet_jax.evaluation.runner` now
writes the errors of that refined transform into every judged row; results files written before it
carry only the estimate's errors. This script computes the same refinement for each judged row that
lacks them (the clouds voxel-downsampled at support radius / 12 as the evaluation does, in the
direction the estimator registered, scored in the pair's direction) and writes the file back in
place (write-then-rename). About 0.35 s per row on one core; a stopped run goes on where it stopped
(each file is written when it is done). benchmarks/registration/fit_verdict.py then labels with
these errors.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))


def refine_file(path: pathlib.Path, layout: pathlib.Path, clouds: dict) -> int:
  """Adds refined errors to the judged rows of one results file; returns how many it added."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax import keypoints as keypoints_lib
  from spinnet_jax.descriptor.presets import get_preset
  from spinnet_jax.evaluation import runner
  from spinnet_jax.registration import metrics, verdict
  results = json.loads(path.read_text())
  protocol = results["protocol"]
  benchmark = "3dlomatch" if protocol.get("benchmark") == "3DLoMatch" else "3dmatch"
  preset = get_preset("3dmatch")
  todo = [r for r in results["pairs"] if "verdict_figures" in r and "refined_rre" not in r]
  if not todo:
    return 0
  datasets = {}
  for row in todo:
    scene = row["scene"]
    if scene not in datasets:
      datasets[scene] = runner.make_dataset(benchmark, layout, scenes=[scene])
    dataset = datasets[scene]
    pair = next(p for p in dataset.pairs
                if p.source == row["source"] and p.target == row["target"])
    for key in (pair.source_key, pair.target_key):
      if key not in clouds:
        points = dataset.load_points(key)
        clouds[key] = keypoints_lib.sample_keypoints(
            points, len(points), "voxel", voxel_size=preset.support_radius / 12)
    estimate = np.asarray(row["estimated_transform"], np.float64).reshape(4, 4)
    # The estimator moved `ransac_source` onto the other fragment; the row's estimate is in the
    # pair's direction (x_target = T x_source).
    moved_source = row.get("ransac_source", row["source"]) == row["source"]
    if moved_source:
      refined = verdict.refine(clouds[pair.source_key], clouds[pair.target_key], estimate, preset)
    else:
      refined = np.linalg.inv(verdict.refine(clouds[pair.target_key], clouds[pair.source_key],
                                             np.linalg.inv(estimate), preset))
    row["refined_rte"] = metrics.translation_error(refined, pair.transform)
    row["refined_rre"] = metrics.rotation_error_deg(refined, pair.transform)
  temporary = path.with_name(path.name + ".tmp")
  temporary.write_text(json.dumps(results))
  os.replace(temporary, path)
  return len(todo)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--rows", nargs="+", required=True,
                      help="results JSON files (or globs) of benchmarks/evaluation/six_scenes.py")
  parser.add_argument("--layout", type=pathlib.Path, default=None,
                      help="the SpinNet layout six_scenes.py wrote (default: <--out>/layout, "
                           "found as the results folder's parent's layout/)")
  args = parser.parse_args()
  paths = sorted({pathlib.Path(p) for pattern in args.rows for p in (glob.glob(pattern) or
                                                                      [pattern])})
  start = time.perf_counter()
  done = 0
  for path in paths:
    layout = args.layout or path.parent.parent / "layout"
    clouds: dict = {}  # per file: one scene's fragments at a time
    added = refine_file(path, layout, clouds)
    done += added
    print(f"{path}: {added} rows refined ({done} in {time.perf_counter() - start:.0f} s)",
          flush=True)


if __name__ == "__main__":
  main()
