"""Seconds per pair of `register` (SC2) end to end, fixed keypoint counts against adaptive rounds.

  python benchmarks/registration/register_seconds.py [--scene 7-scenes-redkitchen]
      [--fixed_pairs 2] [--pairs_per_round 1] [--out results/register_seconds.json] [--list]

docs/evaluation.md's "Anytime registration" table models seconds per pair from the nested rows;
this times them. Pairs come from one scene's committed rows (benchmarks/evaluation/six_scenes/):
for each benchmark (3DMatch, 3DLoMatch) and each number of rounds adaptive 250:1,000 takes on
the rows (1, 2 or 3: benchmarks/evaluation/adaptive.py), the first --pairs_per_round pairs, timed
with `keypoints="adaptive:250:1000"`; the first --fixed_pairs of them also with random:250, 500 and
1,000. Each call describes anew (no descriptor cache), as a user registering that pair alone
would; reading the fragments and compiling are left out (one untimed adaptive call first, on a
pair that takes all three rounds). The benchmark's seconds per pair for adaptive rounds are the
timed seconds of each round count weighted by how often the rows take it. Run it on an idle
machine: describing is nearly all of the time and shares the cores with anything else running.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))
sys.path.insert(0, str(REPO / "benchmarks" / "descriptor"))

FIXED = ("random:250", "random:500", "random:1000")
ADAPTIVE = "adaptive:250:1000"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--scene", default="7-scenes-redkitchen")
  parser.add_argument("--data", type=pathlib.Path,
                      default=REPO.parent / "shared" / "data" / "3dmatch" / "test_2p5cm")
  parser.add_argument("--fixed_pairs", type=int, default=2)
  parser.add_argument("--pairs_per_round", type=int, default=1)
  parser.add_argument("--out", type=pathlib.Path, default=None)
  parser.add_argument("--list", action="store_true", help="print the chosen pairs and stop")
  args = parser.parse_args()
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
  rows_file = REPO / "benchmarks" / "evaluation" / "six_scenes" / f"{args.scene}.json.gz"
  if not rows_file.exists():
    sys.exit(f"no rows for {args.scene} ({rows_file}): run benchmarks/evaluation/six_scenes.py")
  if not (args.data / args.scene).is_dir():
    sys.exit(f"no fragments at {args.data / args.scene}: pass --data (shared/data/3dmatch/"
             "test_2p5cm)")
  # pylint: disable=g-import-not-at-top
  import adaptive
  import describe as describe_bench
  import jax
  import spinnet_jax
  from spinnet_jax import keypoints as keypoints_lib
  from spinnet_jax.errors import RegistrationError

  def cloud(name):
    with np.load(args.data / args.scene / f"{name}.npz") as f:
      return f["points"]

  chosen, shares = [], {}
  for benchmark in ("3dmatch", "3dlomatch"):
    pairs = adaptive.pairs_by_count([str(rows_file)], "default:sc2", benchmark)[args.scene]
    by_rounds = {}
    for key in sorted(pairs, key=lambda k: (int(k[0].split("_")[-1]), int(k[1].split("_")[-1]))):
      if set(pairs[key]) == set(adaptive.COUNTS):
        # How many rounds adaptive 250:1,000 takes on this pair's rows (adaptive.py's rule).
        by_rounds.setdefault(len(adaptive.rounds_taken(pairs[key], "sc2")), []).append(key)
    total = sum(len(v) for v in by_rounds.values())
    shares[benchmark] = {n: len(v) / total for n, v in sorted(by_rounds.items())}
    for n, keys in sorted(by_rounds.items()):
      chosen += [(benchmark, n, key) for key in keys[:args.pairs_per_round]]

  print(f"{describe_bench.cpu_description()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__}; {args.scene}; rounds on the rows: {shares}",
        flush=True)
  if args.list:
    for benchmark, rows_rounds, (source, target) in chosen:
      print(f"{benchmark} {source} -> {target}: {rows_rounds} round(s) on the rows")
    return
  # Compiles the shape buckets of every round (the network's batches, SC2 at 250, 500, 1,000) on
  # a pair that takes all three; any later compile shows as a "Compiling" line in the log.
  warm = max(chosen, key=lambda c: c[1])[2]
  spinnet_jax.register(cloud(warm[0]), cloud(warm[1]), keypoints=ADAPTIVE)
  logging.getLogger("spinnet_jax").info("warm-up done: the timed calls start")
  timed = []
  for i, (benchmark, rows_rounds, (source, target)) in enumerate(chosen):
    specs = (ADAPTIVE, *FIXED) if i < args.fixed_pairs else (ADAPTIVE,)
    s, t = cloud(source), cloud(target)
    for spec in specs:
      counts = keypoints_lib.parse_spec(spec).rounds
      start = time.perf_counter()
      try:
        result = spinnet_jax.register(s, t, keypoints=spec)
        rounds, patches, failed = result.keypoint_rounds, result.patches_described, ""
      except RegistrationError as e:  # no consensus even at the last round: every round ran
        rounds, patches, failed = counts, 2 * counts[-1], str(e)
      seconds = time.perf_counter() - start
      timed.append(dict(benchmark=benchmark, source=source, target=target, spec=spec,
                        seconds=seconds, rows_rounds=rows_rounds, rounds=len(rounds),
                        patches=patches, failed=failed))
      print(f"{benchmark} {source} -> {target} {spec}: {seconds:.1f} s, {patches} patches, "
            f"rounds {tuple(rounds)} (rows: {rows_rounds}){' (failed)' if failed else ''}",
            flush=True)

  print("\n| keypoints a cloud | s per pair (timed) | patches per pair | pairs timed |")
  print("|---|---|---|---|")
  for spec in FIXED:
    done = [r for r in timed if r["spec"] == spec]
    print(f"| fixed {spec.split(':')[1]} | {np.mean([r['seconds'] for r in done]):.1f} | "
          f"{np.mean([r['patches'] for r in done]):.0f} | {len(done)} |")
  adaptive_rows = [r for r in timed if r["spec"] == ADAPTIVE]
  per_round = {}
  for r in adaptive_rows:
    per_round.setdefault(r["rounds"], []).append(r["seconds"])
  for n, seconds in sorted(per_round.items()):
    print(f"| adaptive 250:1,000 ending after round {n} | {np.mean(seconds):.1f} | "
          f"{2 * 250 * 2 ** (n - 1)} | {len(seconds)} |")
  summary = {}
  for benchmark, share in shares.items():
    missing = [n for n in share if n not in per_round]
    if missing:
      print(f"{benchmark}: no timed pair ended after round(s) {missing}; no weighted figure")
      continue
    summary[benchmark] = sum(f * np.mean(per_round[n]) for n, f in share.items())
    print(f"{benchmark}: adaptive 250:1,000, s per pair weighted by the rows' rounds "
          f"{ {n: round(f, 3) for n, f in share.items()} }: {summary[benchmark]:.1f}")
  mismatched = [r for r in adaptive_rows if r["rounds"] != r["rows_rounds"]]
  print(f"pairs whose rounds differ from the rows' simulation: {len(mismatched)} of "
        f"{len(adaptive_rows)}")
  if args.out:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(scene=args.scene, shares=shares, timed=timed,
                                        weighted=summary), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
