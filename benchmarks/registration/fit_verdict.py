"""Fits the registration verdict (spinnet_jax/registration/verdict_model.json) and prints how well
it holds.

  python benchmarks/registration/fit_verdict.py --rows 'results/six_scenes/*_250.json' [--write]

Reads the results JSON files of benchmarks/evaluation/six_scenes.py (every pair of the six staged
3DMatch test scenes, 3DMatch and 3DLoMatch, under each run PROTOCOL:ESTIMATOR): each registered pair
carries the verdict's figures (`spinnet_jax.registration.verdict.measure`, computed the same way for
every estimator and protocol) and the errors against the ground truth of the transform the verdict
is about: the estimate refined by ICP as `spinnet_jax.register` returns it (`refined_rre`,
`refined_rte`; benchmarks/registration/refine_labels.py adds them to rows written before the
evaluation recorded them). The label is RRE < 15 deg and RTE < 30 cm of that transform
(`--labels estimate`: of the unrefined estimate, as the benchmark scores it). Then:

* leave-one-scene-out: for each scene, the model is fitted on the other scenes (both benchmarks,
  every run) and judges this scene's pairs;
* held-out precision and recall of "likely correct" at thresholds 0.50, 0.55, ..., 0.95, then at
  --threshold (default 0.5, stored with the model) per run and benchmark, with a calibration
  table;
* the final model is fitted on everything and, with --write, stored in the package.
"""

from __future__ import annotations

import argparse
import datetime
import glob
import json
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

# pylint: disable=wrong-import-position
from spinnet_jax.registration import verdict  # noqa: E402

OUT = REPO / "spinnet_jax" / "registration" / "verdict_model.json"


def load_samples(patterns: list[str], labels: str = "refined") -> list[dict]:
  """One sample per registered pair of the given results files: its figures, run and label."""
  samples = []
  for pattern in patterns:
    paths = sorted(glob.glob(pattern)) or [pattern]
    for path in paths:
      results = json.loads(pathlib.Path(path).read_text())
      protocol = results["protocol"]
      run = f"{protocol['name']}:{protocol.get('estimator', 'ransac')}"
      benchmark = "3dlomatch" if protocol.get("benchmark") == "3DLoMatch" else "3dmatch"
      keypoints = protocol.get("num_keypoints")
      for row in results["pairs"]:
        if "verdict_figures" not in row:
          continue
        samples.append({"benchmark": benchmark, "scene": row["scene"], "run": run,
                        "keypoints": keypoints, "pair": f"{row['source']}-{row['target']}",
                        "rre": row["rre"], "rte": row["rte"],
                        "correct": _label(row, labels, path),
                        # Rows written before the figures carried it: the protocol's count.
                        "num_keypoints": keypoints, **row["verdict_figures"]})
  return samples


def _label(row: dict, labels: str, path) -> bool:
  """RRE < 15 deg and RTE < 30 cm of the refined transform (or of the estimate)."""
  if labels == "estimate":
    return bool(row["rre"] < 15 and row["rte"] < 0.30)
  if "refined_rre" not in row:
    raise SystemExit(f"{path}: pair {row['source']}-{row['target']} has no refined errors; run "
                     "benchmarks/registration/refine_labels.py --rows on it first, or fit with "
                     "--labels estimate.")
  return bool(row["refined_rre"] < 15 and row["refined_rte"] < 0.30)


def _arrays(samples):
  x = np.stack([verdict.feature_vector(s) for s in samples])
  y = np.array([s["correct"] for s in samples], np.float64)
  return x, y


def _rates(y, p, threshold=verdict.LIKELY_CORRECT) -> dict:
  said = p >= threshold
  tp, fp = int(np.sum(said & (y == 1))), int(np.sum(said & (y == 0)))
  fn, tn = int(np.sum(~said & (y == 1))), int(np.sum(~said & (y == 0)))
  div = lambda a, b: a / b if b else float("nan")  # noqa: E731
  return {"n": len(y), "correct": int(y.sum()), "tp": tp, "fp": fp, "fn": fn, "tn": tn,
          "precision": div(tp, tp + fp), "recall": div(tp, tp + fn),
          "wrong_precision": div(tn, tn + fn), "wrong_recall": div(tn, tn + fp)}


def held_out(samples, l2: float) -> np.ndarray:
  """Each sample's probability from a model fitted without its scene (both benchmarks)."""
  x, y = _arrays(samples)
  groups = np.array([s["scene"] for s in samples])
  p = np.zeros(len(samples))
  for group in np.unique(groups):
    test = groups == group
    model = {"features": verdict.FEATURES, **verdict.fit_logistic(x[~test], y[~test], l2=l2)}
    p[test] = [verdict.probability(s, model) for s, t in zip(samples, test) if t]
  return p


THRESHOLDS = tuple(np.round(np.arange(0.5, 0.951, 0.05), 2))


def threshold_table(samples, p) -> list[str]:
  y = np.array([s["correct"] for s in samples], np.float64)
  lines = ["| threshold | precision (likely correct) | recall |", "|---|---|---|"]
  for threshold in THRESHOLDS:
    r = _rates(y, p, threshold)
    lines.append(f"| {threshold:.2f} | {r['precision']:.3f} | {r['recall']:.3f} |")
  return lines


def report(samples, p, threshold: float = verdict.LIKELY_CORRECT) -> list[str]:
  y = np.array([s["correct"] for s in samples], np.float64)
  lines = ["| held-out judgements | judged | correct | precision (likely correct) | recall | "
           "precision (likely wrong) | recall (likely wrong) |", "|---|---|---|---|---|---|---|"]
  subsets = [("all", np.ones(len(samples), bool))]
  for run in sorted({s["run"] for s in samples}):
    for benchmark in ("3dmatch", "3dlomatch"):
      subsets.append((f"{run}, {benchmark}", np.array(
          [s["run"] == run and s["benchmark"] == benchmark for s in samples])))
    subsets.append((f"{run}, both", np.array([s["run"] == run for s in samples])))
  for name, mask in subsets:
    if not mask.any():
      continue
    r = _rates(y[mask], p[mask], threshold)
    lines.append(f"| {name} | {r['n']} | {r['correct']} | {r['precision']:.3f} | "
                 f"{r['recall']:.3f} | {r['wrong_precision']:.3f} | {r['wrong_recall']:.3f} |")
  lines += ["", "| predicted probability | judged | observed share correct |", "|---|---|---|"]
  edges = [0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0001]
  for lo, hi in zip(edges[:-1], edges[1:]):
    mask = (p >= lo) & (p < hi)
    if mask.any():
      lines.append(f"| {lo:.1f}-{min(hi, 1):.1f} | {int(mask.sum())} | {y[mask].mean():.3f} |")
  return lines


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--rows", nargs="+", required=True,
                      help="results JSON files (or globs) of benchmarks/evaluation/six_scenes.py")
  parser.add_argument("--l2", type=float, default=1.0)
  parser.add_argument("--labels", choices=("refined", "estimate"), default="refined",
                      help="label by the ICP-refined transform register returns (default) or by "
                           "the unrefined estimate")
  parser.add_argument("--threshold", type=float, default=verdict.LIKELY_CORRECT,
                      help="probability from which a registration is called likely correct, "
                           "stored with the model (default 0.5)")
  parser.add_argument("--write", action="store_true", help=f"write {OUT.relative_to(REPO)}")
  args = parser.parse_args()
  samples = load_samples(args.rows, args.labels)
  if not samples:
    raise SystemExit(f"no registered pairs with verdict figures in {args.rows}")
  scenes = sorted({s["scene"] for s in samples})
  print(f"{len(samples)} registrations ({sum(s['correct'] for s in samples)} correct) of "
        f"{len(scenes)} scenes, runs {sorted({s['run'] for s in samples})}")
  p = held_out(samples, args.l2)
  threshold = args.threshold
  print("held-out precision and recall of 'likely correct' at each threshold:\n")
  print("\n".join(threshold_table(samples, p)))
  print(f"\nlikely correct from probability {threshold:.2f} (--threshold)\n")
  print("\n".join(report(samples, p, threshold)))
  published = [q for q, pq in zip(samples, p) if q["run"].startswith("published") and q["correct"]]
  if published:
    shares = np.array([pq for q, pq in zip(samples, p) if q["run"].startswith("published")
                       and q["correct"]])
    print(f"\npublished-protocol successes: {len(published)}, held-out probability median "
          f"{np.median(shares):.3f}, {np.mean(shares > 0.5):.3f} of them above 0.5")
  x, y = _arrays(samples)
  labelled = "ICP-refined transform" if args.labels == "refined" else "estimate"
  model = {"features": list(verdict.FEATURES), **verdict.fit_logistic(x, y, l2=args.l2),
           "likely_correct_threshold": threshold,
           "fitted_on": {
               "date": datetime.date.today().isoformat(), "samples": len(samples),
               "correct": int(y.sum()), "l2": args.l2,
               "runs": sorted({s["run"] for s in samples}),
               "keypoints": sorted({s["keypoints"] for s in samples if s["keypoints"]}),
               "data": f"every 3DMatch and 3DLoMatch pair of {len(scenes)} staged 3DMatch test "
                       "scenes (shared/data/3dmatch/test_2p5cm, 2.5 cm), registered by "
                       "benchmarks/evaluation/six_scenes.py; labels RRE < 15 deg and RTE < 30 cm "
                       f"of the {labelled}",
               "scenes": scenes, "script": "benchmarks/registration/fit_verdict.py"}}
  for name, w in zip(verdict.FEATURES, model["weights"]):
    print(f"  {name:>22}: {w:+.3f}")
  if args.write:
    OUT.write_text(json.dumps(model, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
  main()
