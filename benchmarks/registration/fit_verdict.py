"""Fits the registration verdict (spinnet_jax/registration/verdict_model.json) and prints how well
it holds.

  python benchmarks/registration/fit_verdict.py \\
      [--rows 'benchmarks/evaluation/six_scenes/*.json.gz']
      [--features NAME,...] [--precision 0.95] [--write]

Reads the rows benchmarks/evaluation/six_scenes.py commits for each scene (every 3DMatch and
3DLoMatch pair of the six staged 3DMatch test scenes, at 250, 500 and 1,000 keypoints, under each
run PROTOCOL:ESTIMATOR; or older results JSON files): each registered pair carries the verdict's
figures (`spinnet_jax.registration.verdict.measure`, computed the same way for every estimator and
protocol, the estimator's runner-up included) and the errors against the ground truth of the
transform the verdict is about: the estimate refined by ICP as `spinnet_jax.register` returns it
(`refined_rre`, `refined_rte`). The label is RRE < 15 deg and RTE < 30 cm of that transform
(`--labels estimate`: of the unrefined estimate, as the benchmark scores it). Then:

* leave-one-scene-out: for each scene, the model is fitted on the other scenes (both benchmarks,
  every run and count) and judges this scene's pairs;
* held-out precision and recall of "likely correct" at thresholds 0.50 ... 0.95, the threshold
  (stored with the model) chosen as the lowest whose held-out precision reaches --precision over
  all judgements, then precision and recall per count, run and benchmark at it, with a
  calibration table;
* the final model is fitted on everything and, with --write, stored in the package.

  python benchmarks/registration/fit_verdict.py --judge [MODEL.json]

judges the rows with a stored model instead (default: the one in the package), fitting nothing:
the same tables, at the model's own threshold. With rows of one scene only there is no
leave-one-scene-out, so this is what such rows can say (and a scene the model was fitted on is
not held out: the table says which scenes the model saw).
"""

from __future__ import annotations

import argparse
import datetime
import glob
import gzip
import json
import pathlib
import sys
from typing import Optional

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

# pylint: disable=wrong-import-position
from spinnet_jax.registration import verdict  # noqa: E402

OUT = REPO / "spinnet_jax" / "registration" / "verdict_model.json"
FREE_SPACE = REPO / "benchmarks" / "evaluation" / "six_scenes_free_space"
# The free-space stage re-reads registrations the first stage gives at least this; below it the
# first stage's probability stands (those are called likely wrong whatever the share).
FROM_PROBABILITY = 0.4


def _free_space_shares(free_space: Optional[pathlib.Path], scene: str) -> dict:
  """{run key: ([share per committed row], the rows' fingerprint or None)} from
  free_space_rows.py's file for the scene ({} without one)."""
  path = None if free_space is None else free_space / f"{scene}.json.gz"
  if path is None or not path.exists():
    return {}
  with gzip.open(path, "rt") as f:
    data = json.load(f)
  return {key: (shares, data.get("fingerprints", {}).get(key))
          for key, shares in data["runs"].items()}


def scene_runs(data: dict, free_space: Optional[pathlib.Path] = None) -> dict:
  """{run key: rows} of one scene's rows file (`six_scenes.read_rows`), each row with its scene
  and, from free_space_rows.py's folder `free_space`, its free-space share where the rows do not
  carry their own."""
  # pylint: disable=g-import-not-at-top
  import free_space_rows
  import six_scenes
  shares = _free_space_shares(free_space, data["scene"])
  out = {}
  for key, run in data["runs"].items():
    rows = six_scenes.expand(run)
    run_shares = [None] * len(rows)
    if key in shares:
      run_shares, stamp = shares[key]
      if len(run_shares) != len(rows) or (
          stamp is not None and stamp != free_space_rows.fingerprint(rows)):
        raise SystemExit(f"{free_space}/{data['scene']}.json.gz: the shares of {key} were "
                         "measured on other rows than the committed ones; delete the file "
                         "and rerun benchmarks/registration/free_space_rows.py for that "
                         "scene.")
    for row, share in zip(rows, run_shares):
      row["scene"] = data["scene"]
      if share is not None and "verdict_figures" in row:
        # Rows written since the runner measures the share carry their own: it stands.
        row["verdict_figures"] = {verdict.FREE_SPACE_FIGURE: share, **row["verdict_figures"]}
    out[key] = rows
  return out


def load_samples(patterns: list[str], labels: str = "refined",
                 free_space: Optional[pathlib.Path] = None) -> list[dict]:
  """One sample per registered pair of the given rows files: its figures, run, count and label
  (and, with `free_space`, free_space_rows.py's folder, its free-space share where measured)."""
  sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))
  sys.path.insert(0, str(REPO / "benchmarks" / "registration"))
  import six_scenes  # pylint: disable=g-import-not-at-top
  samples = []
  for pattern in patterns:
    paths = sorted(glob.glob(pattern)) or [pattern]
    for path in paths:
      if str(path).endswith(".json.gz"):
        data = six_scenes.read_rows(pathlib.Path(path))
        scene_rows = []
        for key, rows in scene_runs(data, free_space).items():
          benchmark, run_name, count = key.split("/")
          scene_rows.append(((benchmark, run_name, int(count)), rows))
      else:
        results = json.loads(pathlib.Path(path).read_text())
        protocol = results["protocol"]
        run = f"{protocol['name']}:{protocol.get('estimator', 'ransac')}"
        benchmark = "3dlomatch" if protocol.get("benchmark") == "3DLoMatch" else "3dmatch"
        scene_rows = [((benchmark, run, protocol.get("num_keypoints")), results["pairs"])]
      for (benchmark, run, keypoints), rows in scene_rows:
        for row in rows:
          if "verdict_figures" not in row:
            continue
          samples.append({"benchmark": benchmark, "scene": row["scene"], "run": run,
                          "keypoints": keypoints, "pair": f"{row['source']}-{row['target']}",
                          "rre": row["rre"], "rte": row["rte"],
                          "refined_rre": row.get("refined_rre", row["rre"]),
                          "refined_rte": row.get("refined_rte", row["rte"]),
                          "correct": _label(row, labels, path),
                          "estimator": run.split(":")[1],
                          "num_keypoints": keypoints, **row["verdict_figures"]})
  return samples


def _label(row: dict, labels: str, path) -> bool:
  """RRE < 15 deg and RTE < 30 cm of the refined transform (or of the estimate)."""
  if labels == "estimate":
    return bool(row["rre"] < 15 and row["rte"] < 0.30)
  if "refined_rre" not in row:
    raise SystemExit(f"{path}: pair {row['source']}-{row['target']} has no refined errors (rows "
                     "written before the runner recorded them): rerun six_scenes.py on that "
                     "scene, or fit with --labels estimate.")
  return bool(row["refined_rre"] < 15 and row["refined_rte"] < 0.30)


def _arrays(samples, features):
  x = np.stack([verdict.feature_vector(s, features) for s in samples])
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


def scene_models(samples, l2: float, features) -> dict:
  """{scene: the model fitted on every other scene's samples (both benchmarks)}."""
  x, y = _arrays(samples, features)
  groups = np.array([s["scene"] for s in samples])
  return {str(group): {"features": list(features),
                       **verdict.fit_logistic(x[groups != group], y[groups != group], l2=l2)}
          for group in np.unique(groups)}


def held_out(samples, l2: float, features) -> np.ndarray:
  """Each sample's probability from a model fitted without its scene (both benchmarks)."""
  models = scene_models(samples, l2, features)
  return np.array([verdict.probability(s, models[s["scene"]]) for s in samples])


def _has_share(sample: dict) -> bool:
  return sample.get(verdict.FREE_SPACE_FIGURE) is not None


def free_space_scene_models(samples, l2: float, features, from_probability: float) -> dict:
  """{scene: the verdict fitted as the shipped one is, without that scene}: the first stage fitted
  on the other scenes, and a free-space stage fitted on the other scenes' registrations that carry
  a share, each read through a first stage fitted without the scene and without its own scene
  (nested, so the stage sees first-stage log-odds of scenes their model did not see, as it will in
  use)."""
  x, y = _arrays(samples, features)
  groups = np.array([s["scene"] for s in samples])
  if len(np.unique(groups)) < 3:
    raise SystemExit(f"rows of {sorted(set(groups))}: the free-space stage's leave-one-scene-out "
                     "needs three scenes (the stage of a held-out scene reads first-stage "
                     "log-odds of models that saw neither it nor the scene they judge).")
  shares = np.array([s[verdict.FREE_SPACE_FIGURE] if _has_share(s) else np.nan for s in samples])
  measured = ~np.isnan(shares)
  fit = lambda mask: {"features": list(features), **verdict.fit_logistic(  # noqa: E731
      x[mask], y[mask], l2=l2)}
  logit = lambda model, mask: np.array([verdict.first_stage_log_odds(s, model)  # noqa: E731
                                        for s, m in zip(samples, mask) if m])
  models = {}
  for scene in np.unique(groups):
    own = groups == scene
    inner_z, inner_rows = [], []
    for other in np.unique(groups[~own & measured]):
      rows = (groups == other) & measured
      inner_z.append(logit(fit(~own & (groups != other)), rows))
      inner_rows.append(np.flatnonzero(rows))
    if not inner_rows:
      raise SystemExit(f"no scene but {scene} has free-space shares: the stage cannot be judged "
                       "on scenes it was not fitted on; run free_space_rows.py on another scene.")
    inner_rows = np.concatenate(inner_rows)
    stage = verdict.fit_free_space_stage(np.concatenate(inner_z), shares[inner_rows],
                                         y[inner_rows], from_probability=from_probability, l2=l2)
    models[str(scene)] = {**fit(~own), "free_space": stage}
  return models


def free_space_held_out(samples, l2: float, features, from_probability: float
                        ) -> tuple[np.ndarray, np.ndarray]:
  """Leave-one-scene-out probabilities of the first stage alone and with the free-space stage
  (`free_space_scene_models`); registrations without a share keep the first stage's probability.
  Returns (the first stage's log-odds, the probability with both stages), one per sample."""
  models = free_space_scene_models(samples, l2, features, from_probability)
  first_z = np.array([verdict.first_stage_log_odds(s, models[s["scene"]]) for s in samples])
  both = np.array([verdict.probability(s, models[s["scene"]]) for s in samples])
  return first_z, both


THRESHOLDS = tuple(np.round(np.arange(0.5, 0.951, 0.05), 2))
# The inputs the committed model reads (verdict.FEATURE_FUNCTIONS names them all).
FEATURES = ("match_share", "inlier_share", "inlier_ratio", "keypoint_fitness", "fitness",
            "rmse_voxels", "overlap", "log_icp_rotation_deg", "log_icp_shift_voxels",
            "log_keypoints", "sc2", "runner_up_support_ratio", "runner_up_inlier_ratio",
            "runner_up_keypoint_fitness_ratio", "runner_up_fitness_ratio", "inlier_margin_share")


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
  for count in sorted({s["keypoints"] for s in samples}):
    subsets.append((f"{count} keypoints, every run", np.array(
        [s["keypoints"] == count for s in samples])))
    for run in sorted({s["run"] for s in samples}):
      subsets.append((f"{count}, {run}", np.array(
          [s["run"] == run and s["keypoints"] == count for s in samples])))
      for benchmark in ("3dmatch", "3dlomatch"):
        subsets.append((f"{count}, {run}, {benchmark}", np.array(
            [s["run"] == run and s["benchmark"] == benchmark and s["keypoints"] == count
             for s in samples])))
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


def false_positives(samples, p, threshold: float, precision: float) -> list[str]:
  """What the wrong registrations called likely correct are, per benchmark (errors of the
  transform the label is about), and the threshold each benchmark alone would need for
  `precision`, with its recall."""
  y = np.array([s["correct"] for s in samples], np.float64)
  lines = [f"| benchmark | called likely correct, wrong | distinct pairs | near miss (RRE < 25 deg, "
           f"RTE < 50 cm) | RRE >= 60 deg | of those within 20 deg of 90 or 180 | threshold "
           f"for precision {precision} alone | recall there |", "|---" * 8 + "|"]
  for benchmark in ("3dmatch", "3dlomatch"):
    mask = np.array([s["benchmark"] == benchmark for s in samples])
    if not mask.any():
      continue
    wrong = [s for s, pi, m in zip(samples, p, mask) if m and pi >= threshold and not s["correct"]]
    rre = np.array([s["refined_rre"] for s in wrong])
    rte = np.array([s["refined_rte"] for s in wrong])
    far = rre >= 60
    right_angle = far & (np.abs((rre + 45) % 90 - 45) < 20)
    own = choose_threshold(y[mask], p[mask], precision)
    r = _rates(y[mask], p[mask], own)
    lines.append(f"| {benchmark} | {len(wrong)} | {len({(s['scene'], s['pair']) for s in wrong})} "
                 f"| {int(np.sum((rre < 25) & (rte < 0.5)))} | {int(far.sum())} | "
                 f"{int(right_angle.sum())} | {own:.2f} ({r['precision']:.3f}) | "
                 f"{r['recall']:.3f} |")
  return lines


def choose_threshold(y: np.ndarray, p: np.ndarray, precision: float) -> float:
  """The lowest probability (0.50, 0.51, ... 0.99) whose held-out precision reaches `precision`
  (the highest precision's threshold if none does)."""
  best = (0.0, 0.99)
  for threshold in np.round(np.arange(0.5, 0.995, 0.01), 2):
    r = _rates(y, p, threshold)
    if r["precision"] == r["precision"] and r["precision"] >= precision:
      return float(threshold)
    if r["precision"] == r["precision"] and r["precision"] > best[0]:
      best = (r["precision"], float(threshold))
  return best[1]


def choose_threshold_every_cell(samples, y: np.ndarray, p: np.ndarray, precision: float) -> float:
  """The lowest probability (0.50, 0.51, ... 0.99) at which the held-out precision of every cell
  of a count and a run (its 3DMatch and 3DLoMatch pairs together) reaches `precision`; a cell
  with nothing called likely correct there does not. If no threshold does, the one whose weakest
  cell is best."""
  keys = sorted({(s["keypoints"], s["run"]) for s in samples})
  cells = [np.array([(s["keypoints"], s["run"]) == key for s in samples]) for key in keys]
  best = (-1.0, 0.99)
  for threshold in np.round(np.arange(0.5, 0.995, 0.01), 2):
    precisions = [_rates(y[m], p[m], threshold)["precision"] for m in cells]
    worst = min((q if q == q else -1.0) for q in precisions)  # NaN: nothing said, the cell fails
    if worst >= precision:
      return float(threshold)
    if worst > best[0]:
      best = (worst, float(threshold))
  return best[1]


def _selected_samples(args) -> list[dict]:
  """The rows' samples at --keypoints' counts (all counts without it); exits if none."""
  samples = load_samples(args.rows, args.labels, getattr(args, "free_space", None))
  if args.keypoints:
    counts = {int(k) for k in args.keypoints.split(",")}
    samples = [s for s in samples if s["keypoints"] in counts]
  if not samples:
    raise SystemExit(f"no registered pairs with verdict figures in {args.rows}")
  return samples


def judge(args) -> None:
  """The tables of `report` for a stored model's probabilities on the rows."""
  model = json.loads(pathlib.Path(args.judge).read_text())
  if "free_space" in model and args.free_space is None:
    args.free_space = FREE_SPACE  # the model's second stage reads the shares
  samples = _selected_samples(args)
  seen = model.get("fitted_on", {})
  scenes = sorted({s["scene"] for s in samples})
  overlap = sorted(set(scenes) & set(seen.get("scenes", [])))
  print(f"{len(samples)} registrations ({sum(s['correct'] for s in samples)} correct) of "
        f"{scenes}, keypoints {sorted({s['keypoints'] for s in samples})}, judged by "
        f"{args.judge} (fitted {seen.get('date')} on {seen.get('samples')} registrations at "
        f"keypoints {seen.get('keypoints')}; features {model['features']})")
  print("scenes the model was fitted on (not held out): " + (", ".join(overlap) or "none"))
  p = np.array([verdict.probability(s, model) for s in samples])
  threshold = verdict.likely_correct_threshold(model)
  print(f"\nlikely correct from probability {threshold:.2f} (the model's)\n")
  print("\n".join(threshold_table(samples, p)))
  print()
  print("\n".join(report(samples, p, threshold)))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--rows", nargs="+",
                      default=[str(REPO / "benchmarks" / "evaluation" / "six_scenes" /
                                   "*.json.gz")],
                      help="rows files of benchmarks/evaluation/six_scenes.py (globs), or older "
                           "results JSON files")
  parser.add_argument("--features", default=",".join(FEATURES),
                      help="the model's inputs, comma separated (names of "
                           "verdict.FEATURE_FUNCTIONS)")
  parser.add_argument("--l2", type=float, default=1.0)
  parser.add_argument("--labels", choices=("refined", "estimate"), default="refined",
                      help="label by the ICP-refined transform register returns (default) or by "
                           "the unrefined estimate")
  parser.add_argument("--precision", type=float, default=0.95,
                      help="the held-out precision of 'likely correct' the threshold is chosen "
                           "for (over all judgements)")
  parser.add_argument("--threshold", type=float, default=None,
                      help="a fixed threshold instead of choosing one by --precision")
  parser.add_argument("--every_cell", action="store_true",
                      help="choose the lowest threshold at which every count x run cell (not "
                           "only all judgements) reaches --precision held out")
  parser.add_argument("--keypoints", default=None,
                      help="only rows at these counts (comma separated)")
  parser.add_argument("--free_space", type=pathlib.Path, nargs="?", const=FREE_SPACE,
                      default=None, metavar="DIR",
                      help="fit the free-space stage too, on the shares free_space_rows.py "
                           f"wrote (default folder {FREE_SPACE.relative_to(REPO)}); registrations "
                           "without one keep the first stage's probability")
  parser.add_argument("--from_probability", type=float, default=FROM_PROBABILITY,
                      help="the first-stage probability from which the free-space stage re-reads "
                           "a registration")
  parser.add_argument("--write", action="store_true", help=f"write {OUT.relative_to(REPO)}")
  parser.add_argument("--judge", nargs="?", const=str(OUT), default=None, metavar="MODEL",
                      help="judge the rows with a stored model (default: the package's) "
                           "instead of fitting one")
  args = parser.parse_args()
  if args.judge is not None:
    if args.write:
      raise SystemExit("--judge fits nothing, so there is nothing to --write")
    judge(args)
    return
  features = tuple(args.features.split(","))
  unknown = [f for f in features if f not in verdict.FEATURE_FUNCTIONS]
  if unknown:
    raise SystemExit(f"unknown features {unknown}; choose from {sorted(verdict.FEATURE_FUNCTIONS)}")
  samples = _selected_samples(args)
  scenes = sorted({s["scene"] for s in samples})
  if len(scenes) < 2:
    raise SystemExit(f"rows of {scenes} only: leave-one-scene-out needs at least two scenes "
                     "(fit on one, judge the other); --judge scores these rows with the shipped "
                     "model instead.")
  print(f"{len(samples)} registrations ({sum(s['correct'] for s in samples)} correct) of "
        f"{len(scenes)} scenes, runs {sorted({s['run'] for s in samples})}, keypoints "
        f"{sorted({s['keypoints'] for s in samples})}")
  y = np.array([s["correct"] for s in samples], np.float64)
  measured = np.array([_has_share(s) for s in samples])
  if args.free_space is not None:
    runs = sorted({(s["scene"], s["benchmark"], s["run"], s["keypoints"])
                   for s, m in zip(samples, measured) if m})
    print(f"free-space shares ({args.free_space}): {int(measured.sum())} of {len(samples)} "
          f"registrations, {len(runs)} runs of {len({r[0] for r in runs})} scenes; the stage "
          f"re-reads those the first stage gives at least {args.from_probability}")
    first_z, p = free_space_held_out(samples, args.l2, features, args.from_probability)
    first = 1.0 / (1.0 + np.exp(-np.clip(first_z, -50, 50)))
    print("\nheld out, on the registrations with a share: the first stage alone, then with the "
          "free-space stage, each at the threshold its own held-out precision reaches "
          f"{args.precision} on them:\n")
    for name, probabilities in (("first stage alone", first), ("with free space", p)):
      chosen = choose_threshold(y[measured], probabilities[measured], args.precision)
      print(f"{name}: likely correct from {chosen:.2f}\n")
      print("\n".join(report([s for s, m in zip(samples, measured) if m],
                             probabilities[measured], chosen)))
      print()
  else:
    p = held_out(samples, args.l2, features)
  print("held-out precision and recall of 'likely correct' at each threshold:\n")
  print("\n".join(threshold_table(samples, p)))
  if args.threshold is not None:
    threshold, rule = args.threshold, "given"
  elif args.every_cell:
    threshold = choose_threshold_every_cell(samples, y, p, args.precision)
    rule = f"held-out precision >= {args.precision} in every count x run cell"
  else:
    threshold = choose_threshold(y, p, args.precision)
    rule = f"held-out precision >= {args.precision}"
  print(f"\nlikely correct from probability {threshold:.2f} ({rule})\n")
  print("\n".join(report(samples, p, threshold)))
  print("\nthe held-out false positives, and each benchmark's own threshold:\n")
  print("\n".join(false_positives(samples, p, threshold, args.precision)))
  overall = _rates(y, p, threshold)
  per_count = {str(count): {k: round(v, 3) for k, v in _rates(
      y[mask], p[mask], threshold).items() if k in ("precision", "recall")}
      for count in sorted({s["keypoints"] for s in samples})
      for mask in [np.array([s["keypoints"] == count for s in samples])]}
  x, y = _arrays(samples, features)
  labelled = "ICP-refined transform" if args.labels == "refined" else "estimate"
  stage = {}
  if args.free_space is not None:
    # The stage in use reads first-stage log-odds of scans the first stage never saw: fit it on
    # the held-out ones.
    shares = np.array([s[verdict.FREE_SPACE_FIGURE] for s, m in zip(samples, measured) if m])
    stage = {"free_space": verdict.fit_free_space_stage(
        first_z[measured], shares, y[measured], from_probability=args.from_probability,
        l2=args.l2)}
  model = {"features": list(features), **verdict.fit_logistic(x, y, l2=args.l2), **stage,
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
               "threshold_rule": rule,
               # Leave-one-scene-out, at the stored threshold (README and docs cite these).
               "held_out": {"precision": round(overall["precision"], 3),
                            "recall": round(overall["recall"], 3), "per_count": per_count},
               "scenes": scenes, "script": "benchmarks/registration/fit_verdict.py",
               **({"free_space": {
                   "samples": int(measured.sum()),
                   "scenes": sorted({s["scene"] for s, m in zip(samples, measured) if m}),
                   "from_probability": args.from_probability}} if stage else {})}}
  for name, w in zip(features, model["weights"]):
    print(f"  {name:>32}: {w:+.3f}")
  if args.write:
    OUT.write_text(json.dumps(model, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
  main()
