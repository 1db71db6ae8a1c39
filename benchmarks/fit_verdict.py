"""Fits the registration verdict (spinnet_jax/verdict_model.json) and prints how well it holds.

  python benchmarks/fit_verdict.py --data_dir OUT/layout --cache_dir CACHE [--write]
  (OUT/layout: the folder benchmarks/shared_3dmatch.py lays out; CACHE: its descriptor cache)

Registers every staged 3DMatch and 3DLoMatch pair (--both_directions: also target onto source)
and the synthetic rooms' pairs exactly as `spinnet_jax.register` does (mutual matches, RANSAC,
ICP on the 2.5 cm clouds), from 250 seeded random keypoints per fragment and from a seeded
subset of 60 of them (fewer keypoints give the failures a user meets with small keypoint
counts), with descriptors from the evaluation cache. Each registration gives the verdict's figures (`spinnet_jax.verdict.measure`)
and a label from the ground truth (RRE < 15 deg and RTE < 30 cm). Then:

* leave-one-scene-out: for each scene, the model is fitted on the other scenes and judges this
  one's pairs; precision and recall of "likely correct" (and of "likely wrong") are printed over
  all held-out judgements, overall and per benchmark, with a calibration table;
* the final model is fitted on everything and, with --write, stored in the package.

--data_dir is a 3DMatch layout (`evaluate.py --help`) holding both benchmarks' gt files; the
samples are saved to --samples so that a refit (--from_samples) needs no registration.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

# pylint: disable=wrong-import-position
from spinnet_jax import evaluation, evaluation_cache, metrics, protocols, registration, verdict  # noqa: E402
from spinnet_jax import keypoints as keypoints_lib  # noqa: E402
from spinnet_jax.datasets import fragment_seed  # noqa: E402

SUBSETS = (250, 60)
OUT = REPO / "spinnet_jax" / "verdict_model.json"


def _samples_of(dataset, benchmark: str, cache_dir, seed: int,
                directions=("forward",)) -> list[dict]:
  backend = evaluation.spinnet_backend("3dmatch")
  preset = backend.preset
  protocol = protocols.make_protocol("default", dataset, preset, num_keypoints=250, seed=seed)
  cache = evaluation_cache.DescriptorCache(cache_dir)
  described = evaluation.describe_fragments(dataset, backend, protocol, cache)
  print(f"{benchmark}: {len(dataset.pairs)} pairs, {cache.hits} of {len(described)} fragments "
        "from the cache", flush=True)
  voxel = preset.support_radius / 12
  down = {}
  for key in described:
    points = dataset.load_points(key)
    down[key] = keypoints_lib.sample_keypoints(points, len(points), "voxel", voxel_size=voxel)
  samples = []
  for pair in dataset.pairs:
    for direction in directions:
      src, tgt = (pair.source_key, pair.target_key) if direction == "forward" else (
          pair.target_key, pair.source_key)
      truth = pair.transform if direction == "forward" else np.linalg.inv(pair.transform)
      for count in SUBSETS:
        (kp_s, d_s), (kp_t, d_t) = described[src], described[tgt]
        rng = np.random.default_rng([seed, count, fragment_seed(seed, src),
                                     fragment_seed(seed, tgt)])
        take_s = rng.choice(len(kp_s), min(count, len(kp_s)), replace=False)
        take_t = rng.choice(len(kp_t), min(count, len(kp_t)), replace=False)
        kp_s, d_s, kp_t, d_t = kp_s[take_s], d_s[take_s], kp_t[take_t], d_t[take_t]
        start = time.perf_counter()
        matches = metrics.mutual_nearest_neighbours(d_s, d_t)
        ransac = registration.ransac_on_correspondences(
            kp_s, kp_t, matches, distance_threshold=preset.support_radius / 6, seed=seed)
        transform = registration.refine_with_icp(down[src], down[tgt], ransac.transform,
                                                 distance_threshold=2 * voxel).transform
        figures = verdict.measure(down[src], down[tgt], kp_s, kp_t, matches, ransac.transform,
                                  ransac.fitness, transform, voxel=voxel,
                                  inlier_distance=preset.support_radius / 6)
        rre = metrics.rotation_error_deg(transform, truth)
        rte = metrics.translation_error(transform, truth)
        samples.append({"benchmark": benchmark, "scene": pair.scene, "source": src[1],
                        "target": tgt[1], "keypoints": count, "overlap_gt": pair.overlap,
                        "rre": rre, "rte": rte, "correct": bool(rre < 15 and rte < 0.30),
                        "seconds": time.perf_counter() - start, **figures})
    print(f"  {pair.scene}/{pair.source}-{pair.target}: done ({len(samples)} samples)",
          flush=True)
  return samples


def _arrays(samples):
  x = np.stack([verdict.feature_vector(s) for s in samples])
  y = np.array([s["correct"] for s in samples], np.float64)
  return x, y


def _rates(y, p, threshold=verdict.LIKELY_CORRECT) -> dict:
  said = p >= threshold
  tp, fp = int(np.sum(said & (y == 1))), int(np.sum(said & (y == 0)))
  fn, tn = int(np.sum(~said & (y == 1))), int(np.sum(~said & (y == 0)))
  div = lambda a, b: a / b if b else float("nan")
  return {"n": len(y), "correct": int(y.sum()), "tp": tp, "fp": fp, "fn": fn, "tn": tn,
          "precision": div(tp, tp + fp), "recall": div(tp, tp + fn),
          "wrong_precision": div(tn, tn + fn), "wrong_recall": div(tn, tn + fp)}


def held_out(samples, l2: float) -> np.ndarray:
  """Each sample's probability from a model fitted without its scene."""
  x, y = _arrays(samples)
  groups = np.array([f"{s['benchmark'].replace('3dlomatch', '3dmatch')}:{s['scene']}"
                     for s in samples])
  p = np.zeros(len(samples))
  for group in np.unique(groups):
    test = groups == group
    model = {"features": verdict.FEATURES, **verdict.fit_logistic(x[~test], y[~test], l2=l2)}
    p[test] = [verdict.probability(s, model) for s, t in zip(samples, test) if t]
  return p


def report(samples, p) -> list[str]:
  y = np.array([s["correct"] for s in samples], np.float64)
  lines = ["| held-out set | judged | correct | precision (likely correct) | recall | "
           "precision (likely wrong) | recall (likely wrong) |", "|---|---|---|---|---|---|---|"]
  subsets = [("all", np.ones(len(samples), bool))]
  for name in ("3dmatch", "3dlomatch", "synthetic"):
    subsets.append((name, np.array([s["benchmark"] == name for s in samples])))
  for count in SUBSETS:
    subsets.append((f"{count} keypoints", np.array([s["keypoints"] == count for s in samples])))
  for name, mask in subsets:
    if not mask.any():
      continue
    r = _rates(y[mask], p[mask])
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
  parser.add_argument("--data_dir", help="the 3DMatch layout benchmarks/shared_3dmatch.py "
                      "writes (OUT/layout); needed unless --from_samples")
  parser.add_argument("--cache_dir", help="descriptor cache holding (or to hold) its "
                      "fragments' descriptors")
  parser.add_argument("--synthetic_cache_dir", default=None,
                      help="descriptor cache for the synthetic rooms (default --cache_dir)")
  parser.add_argument("--samples", default=str(REPO / "results" / "verdict_samples.json"))
  parser.add_argument("--from_samples", action="store_true", help="refit from --samples only")
  parser.add_argument("--no_synthetic", action="store_true")
  parser.add_argument("--both_directions", action="store_true",
                      help="also register every pair target onto source (twice the time)")
  parser.add_argument("--extra_samples", default=None,
                      help="samples of an earlier run (e.g. the synthetic rooms) to add")
  parser.add_argument("--l2", type=float, default=1.0)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--write", action="store_true", help=f"write {OUT.relative_to(REPO)}")
  args = parser.parse_args()
  if not args.from_samples and not args.data_dir:
    parser.error("--data_dir is needed (or --from_samples to refit from stored samples)")
  samples_path = pathlib.Path(args.samples)
  if args.from_samples:
    samples = json.loads(samples_path.read_text())
  else:
    samples = []
    directions = ("forward", "reverse") if args.both_directions else ("forward",)
    for name in ("3dmatch", "3dlomatch"):
      samples += _samples_of(evaluation.make_dataset(name, args.data_dir, seed=args.seed), name,
                             args.cache_dir, args.seed, directions)
    if args.extra_samples:
      samples += json.loads(pathlib.Path(args.extra_samples).read_text())
    elif not args.no_synthetic:
      samples += _samples_of(evaluation.make_dataset("synthetic", seed=args.seed), "synthetic",
                             args.synthetic_cache_dir or args.cache_dir, args.seed, directions)
    samples_path.parent.mkdir(parents=True, exist_ok=True)
    samples_path.write_text(json.dumps(samples, indent=0))
    print(f"wrote {len(samples)} samples to {samples_path}")
  p = held_out(samples, args.l2)
  print("\n".join(report(samples, p)))
  x, y = _arrays(samples)
  model = {"features": list(verdict.FEATURES), **verdict.fit_logistic(x, y, l2=args.l2),
           "fitted_on": {
               "date": datetime.date.today().isoformat(), "samples": len(samples),
               "correct": int(y.sum()), "l2": args.l2,
               "data": "staged 3DMatch (62 pairs) and 3DLoMatch (33 pairs) fragments of "
                       "shared/data/3dmatch (2.5 cm), source onto target, from 250 and 60 "
                       "seeded random keypoints, plus the synthetic rooms (evaluate.py "
                       "--dataset synthetic; both directions, 250, 100 and 40 keypoints); "
                       "labels RRE < 15 deg and RTE < 30 cm",
               "script": "benchmarks/fit_verdict.py"}}
  for name, w in zip(verdict.FEATURES, model["weights"]):
    print(f"  {name:>22}: {w:+.3f}")
  if args.write:
    OUT.write_text(json.dumps(model, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
  main()
