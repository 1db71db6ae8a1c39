"""Anytime registration: RR against patches described per pair, fixed counts against adaptive.

  python benchmarks/evaluation/adaptive.py [--rows 'benchmarks/evaluation/six_scenes/*.json.gz']
      [--run default:sc2] [--stop 0.8] [--verdict held_out|shipped] [--plot docs/adaptive_rr.png]
      [--patch_seconds 0.0556] [--timed 31.0,63.1,128.7,35.4,68.3,137.5]

From the six-scene rows (benchmarks/evaluation/six_scenes.py: every pair at 250, 500 and 1,000
keypoints a fragment, from nested descriptions, so the 250 of a row at 500 are the 250 of the row at
250). `register(..., keypoints="adaptive:250:1000")` registers a pair at 250 keypoints a cloud,
stops if the verdict's probability reaches the stop (keypoints.ADAPTIVE_STOP, 0.97), else describes
250 more a cloud and registers at 500, then at 1,000: on those rows its outcome is the first row
(250, 500, 1,000) whose verdict probability reaches the stop (--stop for another), or the 1,000 row.
The verdict is, for each scene, one fitted as fit_verdict.py fits the package's on the other scenes'
rows (held out; `--verdict shipped`: the package's model, in sample on the scenes it was fitted on,
`fitted_on.scenes` in verdict_model.json). Patches per pair count both clouds at the last round, as
a user registering that pair alone would describe them. Seconds per pair: the patches at
--patch_seconds each (docs/speed.md: 18.0 patches/s end to end on the 2-core AMD VM, idle), each
round's estimator seconds from the rows, and --round_seconds per round for ICP and the verdict
(timed on the same VM, docs/evaluation.md). With --timed, the seconds `register` took end to end
(benchmarks/registration/register_seconds.py) instead: three for fixed 250, 500, 1,000, then three
for an adaptive pair that stops after one, two, three rounds, weighted by how often the pairs take
each number of rounds. Prints one table per benchmark (mean RR over scenes, mean patches, mean
seconds, the share of pairs ending after each round) and, with --plot, RR against patches as a PNG.
"""

from __future__ import annotations

import argparse
import glob
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))
sys.path.insert(0, str(REPO / "benchmarks" / "registration"))

# pylint: disable=wrong-import-position
import fit_verdict  # noqa: E402
import six_scenes  # noqa: E402

COUNTS = six_scenes.COUNTS


def pairs_by_count(paths: list[str], run: str, benchmark: str) -> dict:
  """{scene: {pair: {count: row}}} for the rows of `run` on `benchmark`."""
  out = {}
  for path in paths:
    data = six_scenes.read_rows(pathlib.Path(path))
    # Each row with its free-space share (rows written before the runner measured it: from
    # free_space_rows.py's side file, as fit_verdict.py reads them).
    runs = fit_verdict.scene_runs(data, fit_verdict.FREE_SPACE)
    for count in COUNTS:
      found = runs.get(six_scenes.run_key(benchmark, run, count))
      if found is None:
        continue
      for row in found:
        if not row.get("eligible"):
          continue
        key = (row["source"], row["target"])
        out.setdefault(data["scene"], {}).setdefault(key, {})[count] = row
  return out


def stops_here(row: dict, estimator: str, stop: float | None = None,
               model: dict | None = None) -> bool:
  """Whether the verdict (`model`, default the committed one) ends the rounds at this row: its
  probability at least `stop` (default `keypoints.ADAPTIVE_STOP`, where `register` stops)."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax import keypoints
  from spinnet_jax.registration import verdict
  if "verdict_figures" not in row:
    return False
  figures = {**row["verdict_figures"], "estimator": estimator}
  stop = keypoints.ADAPTIVE_STOP if stop is None else stop
  return verdict.probability(figures, model) >= stop


def rounds_taken(rows: dict, estimator: str, cap: int = COUNTS[-1],
                 stop: float | None = None, model: dict | None = None) -> list[int]:
  """The counts adaptive 250:cap registers one pair at: up to the first row whose verdict reaches
  the stop, or the cap."""
  taken = []
  for count in [c for c in COUNTS if c <= cap]:
    taken.append(count)
    if stops_here(rows[count], estimator, stop, model):
      break
  return taken


def _returned_correct(row: dict) -> bool:
  return bool(row.get("refined_rre", 180.0) < 15.0 and row.get("refined_rte", 1e9) < 0.30)


def policies(rows: dict, estimator: str, round_seconds: float,
             stop: float | None = None, model: dict | None = None) -> dict:
  """{policy: (registered, patches, seconds besides describing, returned transform correct,
  rounds)} of one pair under each policy; registered is the benchmark's success of the estimate
  (RMSE over the ground-truth correspondences < 0.2 m), correct is RRE < 15 deg and RTE < 30 cm
  of the transform `register` returns (the estimate refined by ICP), the verdict's label."""
  out = {}
  for count in COUNTS:
    row = rows[count]
    out[f"fixed {count}"] = (bool(row.get("registered")), 2 * count,
                             row.get("estimate_s", 0.0) + round_seconds, _returned_correct(row),
                             1)
  for cap in (500, 1000):
    taken = rounds_taken(rows, estimator, cap, stop, model)
    seconds = sum(rows[count].get("estimate_s", 0.0) + round_seconds for count in taken)
    last = rows[taken[-1]]
    out[f"adaptive 250:{cap}"] = (bool(last.get("registered")), 2 * taken[-1], seconds,
                                  _returned_correct(last), len(taken))
  return out


def held_out_models(paths: list[str]) -> dict:
  """{scene: a verdict fitted as fit_verdict.py fits the shipped one (its features, l2 = 1, and,
  where the shipped model has one, the free-space stage), on every other scene's rows}: the
  verdict a scene's stops would see had it not been fitted on."""
  from spinnet_jax.registration import verdict  # pylint: disable=g-import-not-at-top
  shipped = verdict.fitted_model()
  stage = shipped.get("free_space")
  samples = fit_verdict.load_samples(paths, free_space=fit_verdict.FREE_SPACE if stage else None)
  scenes = sorted({s["scene"] for s in samples})
  if len(scenes) < 2:
    raise SystemExit(f"rows of {scenes} only: --verdict held_out needs two scenes or more")
  if stage:
    return fit_verdict.free_space_scene_models(samples, 1.0, shipped["features"],
                                               stage["from_probability"])
  return fit_verdict.scene_models(samples, 1.0, shipped["features"])


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--rows", default=str(REPO / "benchmarks" / "evaluation" / "six_scenes" /
                                            "*.json.gz"))
  parser.add_argument("--run", default="default:sc2")
  parser.add_argument("--patch_seconds", type=float, default=1 / 18.0)
  parser.add_argument("--round_seconds", type=float, default=0.15,
                      help="ICP and the verdict per round (seconds)")
  parser.add_argument("--stop", type=float, default=None,
                      help="end the adaptive rounds from this verdict probability (default: "
                           "keypoints.ADAPTIVE_STOP, as register does)")
  parser.add_argument("--verdict", choices=("held_out", "shipped"), default="held_out",
                      help="the verdict that ends the rounds: for each scene, one fitted on the "
                           "other scenes' rows (default), or the package's model (in sample "
                           "on the scenes its verdict_model.json names)")
  parser.add_argument("--timed", default=None,
                      help="end-to-end seconds a pair, comma separated: fixed 250, 500, 1,000, "
                           "then adaptive after one, two, three rounds (register_seconds.py)")
  parser.add_argument("--plot", type=pathlib.Path, default=None)
  args = parser.parse_args()
  timed = None
  if args.timed:
    timed = [float(t) for t in args.timed.split(",")]
    if len(timed) != 2 * len(COUNTS):
      parser.error(f"--timed takes {2 * len(COUNTS)} seconds (fixed {COUNTS}, then adaptive after "
                   f"1 to {len(COUNTS)} rounds), got {len(timed)}")
  paths = sorted(glob.glob(args.rows))
  models = held_out_models(paths) if args.verdict == "held_out" else {}
  estimator = args.run.split(":")[1]
  curves = {}
  for benchmark in ("3dmatch", "3dlomatch"):
    by_scene = pairs_by_count(paths, args.run, benchmark)
    table = {}
    for scene, pairs in by_scene.items():
      for rows in pairs.values():
        if set(rows) != set(COUNTS):
          continue
        for policy, values in policies(rows, estimator, args.round_seconds, args.stop,
                                       models.get(scene)).items():
          table.setdefault(policy, {}).setdefault(scene, []).append(values)
    print(f"\n{benchmark}, {args.run}, {len(by_scene)} scenes ({', '.join(sorted(by_scene))}), "
          f"verdict: {args.verdict}\n")
    print("| keypoints a cloud | RR (mean over scenes) | returned transform correct | patches per "
          f"pair | seconds per pair{' (timed)' if timed else ''} | pairs ending after round "
          f"{' / '.join(str(n) for n in range(1, len(COUNTS) + 1))} (%) |")
    print("|---|---|---|---|---|---|")
    curves[benchmark] = []
    for policy, scenes in table.items():
      rr = np.mean([np.mean([v[0] for v in values]) for values in scenes.values()])
      patches = np.mean([v[1] for values in scenes.values() for v in values])
      pooled = [v for values in scenes.values() for v in values]
      shares = [np.mean([v[4] == n for v in pooled]) for n in range(1, len(COUNTS) + 1)]
      if timed is None:
        seconds = np.mean([v[1] * args.patch_seconds + v[2] for v in pooled])
      elif policy.startswith("fixed"):
        seconds = timed[COUNTS.index(int(policy.split()[1]))]
      else:
        seconds = float(np.dot(shares, timed[len(COUNTS):]))
      curves[benchmark].append((policy, patches, rr))
      correct = np.mean([np.mean([v[3] for v in values]) for values in scenes.values()])
      ends = " / ".join(f"{100 * s:.1f}" for s in shares)
      print(f"| {policy} | {100 * rr:.1f} | {100 * correct:.1f} | {patches:.0f} | {seconds:.1f} | "
            f"{ends} |")
  if args.plot:
    from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
    fig = Figure(figsize=(9, 4))
    for n, (benchmark, points) in enumerate(curves.items()):
      ax = fig.add_subplot(1, 2, n + 1)
      fixed = [p for p in points if p[0].startswith("fixed")]
      ax.plot([p[1] for p in fixed], [100 * p[2] for p in fixed], "o-", label="fixed")
      for policy, patches, rr in points:
        if policy.startswith("adaptive"):
          ax.plot(patches, 100 * rr, "s", label=policy)
      ax.set_xlabel("patches described per pair")
      ax.set_ylabel("registration recall (%)")
      ax.set_title(benchmark)
      ax.legend()
    fig.tight_layout()
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.plot, dpi=110)
    print(f"wrote {args.plot}")


if __name__ == "__main__":
  main()
