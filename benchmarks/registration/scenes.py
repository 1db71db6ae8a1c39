"""Whole scenes from their scans: `spinnet_jax.reconstruct` on every fragment of each staged scene.

  python benchmarks/registration/scenes.py --cache_dir CACHE [--scenes a,b] [--num_keypoints 250]
      [--pairs auto|all] [--edge_probability P] [--out benchmarks/registration/scenes]
      [--rows_dir DIR ...] [--table_only]

For each of the six staged 3DMatch test scenes (`../shared/data/3dmatch/test_2p5cm/`: every
fragment with its pose), `reconstruct` places all fragments (SC2, --num_keypoints a fragment,
seed 0: the keypoints and descriptors of benchmarks/evaluation/six_scenes.py, so its descriptor
cache serves both). From the poses, the relative pose of every gt.log pair (fragment j into i,
T_i^-1 T_j) is scored as the 3DMatch benchmark scores a pairwise registration: registered when
its RMSE over the gt.info correspondences is below 0.2 m, recall averaged over scenes. A scene
that falls apart is scored group by group (a pair in one group from that group's poses, as
`SceneResult.group_poses` gives them); pairs across groups fail. Beside it: the same pairs
chained as `spinnet-register --sequence`
chains them (each fragment onto the previous one, in index order, from the same registrations)
and pairwise SC2 from the six-scene rows at the same count; the share of fragments within
15 deg / 30 cm of their true pose relative to the reference; seconds per scene after describing.
Each scene's figures go to --out/<scene>.json (committed); the table is built from those files.
The same registrations are also re-solved at other edge bars (`scene.solve`, as
`reconstruct(min_probability=...)` would; BARS): `at_bars` in each file, the second table (the
re-solve at reconstruct's own bar is checked to give reconstruct's figures: `at_bars_check`), and
at its own bar without the free-space check (`without_free_space`, the third table). Each file
also lists every registered candidate pair with its errors against the true poses (`edges`), and
the fourth table reads them: the wrong edges above the bar, those free space rejected, and those
the graph kept.
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "3dmatch"
OUT = REPO / "benchmarks" / "registration" / "scenes"
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))


def _pairs(benchmark: str, scene: str, layout: pathlib.Path):
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import runner
  dataset = runner.make_dataset(benchmark, layout, scenes=[scene])
  return [p for p in dataset.pairs if p.registration_eligible and p.information is not None]


def _recall(pairs, group_poses: list) -> float:
  """The share of pairs whose relative pose has RMSE < 0.2 m, each pair's pose from the group that
  holds both its fragments (`SceneResult.group_poses`; a dict is one group); pairs across groups or
  with an unplaced fragment are misses."""
  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import metrics
  groups = [group_poses] if isinstance(group_poses, dict) else group_poses
  hits = []
  for pair in pairs:
    source, target = pair.source, pair.target
    poses = next((g for g in groups if g.get(source) is not None and g.get(target) is not None),
                 None)
    if poses is None:
      hits.append(False)
      continue
    estimate = np.linalg.inv(poses[target]) @ poses[source]
    frame = pair.information_frame
    hits.append(metrics.registration_rmse(estimate @ frame, pair.transform @ frame,
                                          pair.information) < 0.2)
  return float(np.mean(hits)) if hits else float("nan")


def _chained(names: list, edges: list) -> dict:
  """--sequence's poses: each fragment onto the one before it, from the registrations made;
  a failed or missing link leaves the rest unplaced."""
  transforms = {(e.source, e.target): e.transform for e in edges}
  poses, pose = {names[0]: np.eye(4)}, np.eye(4)
  for previous, name in zip(names, names[1:]):
    link = transforms.get((name, previous))
    if link is None and transforms.get((previous, name)) is not None:
      link = np.linalg.inv(transforms[(previous, name)])
    if link is None or pose is None:
      pose = None
    else:
      pose = pose @ link
    poses[name] = pose
  return poses


BARS = (0.52, 0.7, 0.8, 0.85, 0.9, 0.95)  # edge bars re-solved from each scene's registrations


def _at_bars(result, files: list, truth: dict, pairs: dict, own: float, bars=BARS) -> dict:
  """The scene re-solved from the same registrations at each edge bar (`scene.solve`, as
  `reconstruct(min_probability=bar)` would, without registering again): {bar: figures}, and at
  reconstruct's own bar without the free-space check ("without_free_space")."""
  # pylint: disable=g-import-not-at-top
  from types import SimpleNamespace
  from spinnet_jax import keypoints
  from spinnet_jax.descriptor import presets
  from spinnet_jax.registration import scene as scene_lib
  from spinnet_jax.registration import verdict
  from spinnet_jax.storage import io
  threshold = verdict.likely_correct_threshold()
  registered = [(e.source, e.target, None if e.transform is None else SimpleNamespace(
      transform=e.transform, verdict=SimpleNamespace(
          probability=e.probability, likely_correct=e.probability >= threshold)),
      e.why if e.transform is None else None) for e in result.edges]
  radius = presets.get_preset("3dmatch").support_radius  # reconstruct's default model
  # The clouds at the preset's voxel, as reconstruct thinned them (it does not return them).
  downs = {p.stem: keypoints.voxel_downsample(io.read_point_cloud(p), radius / 12) for p in files}
  names = [p.stem for p in files]
  out = {}
  for bar, free_space in [(b, True) for b in bars] + [(own, False)]:
    solved = scene_lib.solve(names, registered, downs, radius, result.reference, bar,
                             free_space=free_space)
    key = f"{bar:g}" if free_space else "without_free_space"
    out[key] = {"placed_within_15deg_30cm": _placed(solved, truth),
                "unplaced": len(solved.unplaced), "groups": len(solved.groups),
                **{b: _recall(p, solved.group_poses) for b, p in pairs.items()}}
  return out


def _edges(result, truth: dict) -> list[dict]:
  """Every registered candidate pair: its probability, share, whether and why used, and its
  errors against the true relative pose (what "what limits it" reads)."""
  from spinnet_jax.registration import metrics  # pylint: disable=g-import-not-at-top
  out = []
  for e in result.edges:
    row = {"source": e.source, "target": e.target, "used": e.used, "why": e.why,
           "probability": None if e.probability != e.probability else round(e.probability, 4),
           "free_space": None if e.free_space != e.free_space else round(e.free_space, 4)}
    if e.transform is not None:
      true_pose = np.linalg.inv(truth[e.target]) @ truth[e.source]
      row["rre"] = round(float(metrics.rotation_error_deg(e.transform, true_pose)), 2)
      row["rte"] = round(float(metrics.translation_error(e.transform, true_pose)), 3)
    out.append(row)
  return out


def _within(rre_deg: float, rte_m: float) -> bool:
  """Right, as the placed share and the edges' table count it: within 15 deg and 30 cm."""
  return rre_deg < 15 and rte_m < 0.30


def _wrong(edge: dict) -> bool:
  return "rre" in edge and not _within(edge["rre"], edge["rte"])


def edge_table(out: pathlib.Path, count: int) -> list[str]:
  """Per scene: edges at or above the bar, how many are wrong (15 deg / 30 cm from the truth),
  what free space rejected, and the wrong edges the graph used."""
  results = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
  results = [r for r in results if r["num_keypoints"] == count and "edges" in r]
  if not results:
    return []
  lines = [f"Edges at or above the bar ({count} keypoints), against the true poses: right / "
           "wrong, what the free-space check rejected (right / wrong), and the wrong edges "
           "the graph kept", "",
           "| scene | above the bar: right / wrong | free space rejected: right / wrong | "
           "used: right / wrong | wrong edges used (source onto target: probability, share, "
           "RRE deg, RTE m) |", "|---|---|---|---|---|"]
  for r in results:
    above = [e for e in r["edges"] if e.get("probability") is not None and
             e["probability"] >= r["edge_probability"] and "rre" in e]
    free = [e for e in above if e["why"].startswith("occupies free space")]
    used = [e for e in r["edges"] if e["used"]]
    wrong_used = [e for e in used if _wrong(e)]
    listed = "; ".join(
        f"{e['source'].split('_')[-1]} onto {e['target'].split('_')[-1]}: "
        f"{e['probability']:.3f}, {'-' if e['free_space'] is None else e['free_space']}, "
        f"{e['rre']:.0f}, {e['rte']:.2f}" for e in wrong_used)
    counts = [f"{sum(not _wrong(e) for e in edges)} / {sum(_wrong(e) for e in edges)}"
              for edges in (above, free, used)]
    lines.append(f"| {r['scene']} | {' | '.join(counts)} | {listed or 'none'} |")
  return lines


def _placed(result, truth: dict) -> float:
  """The share of scans within 15 deg / 30 cm of their true pose relative to the reference."""
  from spinnet_jax.registration import metrics  # pylint: disable=g-import-not-at-top
  reference, placed = result.reference, 0
  for name, pose in result.poses.items():
    true_pose = np.linalg.inv(truth[reference]) @ truth[name]
    placed += _within(metrics.rotation_error_deg(pose, true_pose),
                      metrics.translation_error(pose, true_pose))
  return placed / len(truth)


def run_scene(scene: str, args, layout: pathlib.Path) -> dict:
  # pylint: disable=g-import-not-at-top
  import spinnet_jax
  from spinnet_jax.registration import scene as scene_lib
  folder = args.data / "test_2p5cm" / scene
  files = sorted(folder.glob("cloud_bin_*.npz"), key=lambda p: int(p.stem.split("_")[-1]))
  names = [p.stem for p in files]
  truth = {p.stem: np.load(p)["pose_fragment_to_scene"] for p in files}
  bar = scene_lib.EDGE_PROBABILITY if args.edge_probability is None else args.edge_probability
  start = time.perf_counter()
  result = spinnet_jax.reconstruct({p.stem: p for p in files}, keypoints=f"random:"
                                   f"{args.num_keypoints}", cache_dir=args.cache_dir,
                                   pairs=args.pairs, min_probability=bar)
  total = time.perf_counter() - start
  chained = _chained(names, result.edges)
  out = {"scene": scene, "fragments": len(names), "num_keypoints": args.num_keypoints,
         "edge_probability": bar, "candidates": result.candidates,
         "registered_pairs": len(result.edges),
         "used_edges": sum(e.used for e in result.edges), "groups": len(result.groups),
         "unplaced": result.unplaced, "placed_within_15deg_30cm": _placed(result, truth),
         "seconds_after_describing": total - result.timings["describe"],
         "seconds_describing": result.timings["describe"], "timings": result.timings,
         "rejected": {}}
  for edge in result.edges:
    if not edge.used:
      kind = edge.why.split(" (")[0].split(":")[0]
      out["rejected"][kind] = out["rejected"].get(kind, 0) + 1
  out["edges"] = _edges(result, truth)
  pairs = {benchmark: _pairs(benchmark, scene, layout) for benchmark in ("3dmatch", "3dlomatch")}
  for benchmark, scored in pairs.items():
    out[benchmark] = {"pairs": len(scored), "recall": _recall(scored, result.group_poses),
                      "recall_chained": _recall(scored, chained)}
  out["at_bars"] = _at_bars(result, files, truth, pairs, bar, bars=sorted({*BARS, bar}))
  # The re-solve at reconstruct's own bar must give reconstruct's figures (said, not assumed).
  own = out["at_bars"][f"{bar:g}"]
  out["at_bars_check"] = bool(
      own["placed_within_15deg_30cm"] == out["placed_within_15deg_30cm"] and
      all(own[b] == out[b]["recall"] for b in pairs))
  if not out["at_bars_check"]:
    logging.warning("%s: re-solved at %g, the figures differ from reconstruct's: %s", scene,
                    bar, own)
  return out


def pairwise_rr(rows_dirs: list[pathlib.Path], scene: str, benchmark: str, count: int) -> float:
  """SC2's RR on the scene's pairs from the first of `rows_dirs` whose rows hold that run."""
  import six_scenes  # pylint: disable=g-import-not-at-top
  for rows_dir in rows_dirs:
    path = six_scenes.rows_path(rows_dir, scene)
    if not path.exists():
      continue
    run = six_scenes.read_rows(path)["runs"].get(six_scenes.run_key(benchmark, "default:sc2",
                                                                      count))
    if run is not None:
      return run["summary"].get("RR", float("nan"))
  return float("nan")


def table(out: pathlib.Path, rows_dirs: list[pathlib.Path], count: int) -> list[str]:
  results = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
  results = [r for r in results if r["num_keypoints"] == count]
  if not results:
    return []
  lines = [f"{count} keypoints per fragment, SC2; recall (%) of the relative poses of the gt.log "
           "pairs (RMSE < 0.2 m)", "",
           "| scene | fragments | 3DMatch reconstruct | chained | pairwise | 3DLoMatch "
           "reconstruct | chained | pairwise | placed (15 deg / 30 cm) | unplaced (groups) | s "
           "after describing |", "|---|" * 11 + "|"[:0]]
  lines[-1] = "|" + "---|" * 11
  cells = {k: [] for k in ("m", "mc", "mp", "l", "lc", "lp", "placed")}
  for r in results:
    m, lo = r["3dmatch"], r["3dlomatch"]
    mp = pairwise_rr(rows_dirs, r["scene"], "3dmatch", count)
    lp = pairwise_rr(rows_dirs, r["scene"], "3dlomatch", count)
    for key, value in zip(cells, (m["recall"], m["recall_chained"], mp, lo["recall"],
                                  lo["recall_chained"], lp, r["placed_within_15deg_30cm"])):
      cells[key].append(value)
    lines.append(f"| {r['scene']} | {r['fragments']} | {100 * m['recall']:.1f} | "
                 f"{100 * m['recall_chained']:.1f} | {100 * mp:.1f} | {100 * lo['recall']:.1f} | "
                 f"{100 * lo['recall_chained']:.1f} | {100 * lp:.1f} | "
                 f"{100 * r['placed_within_15deg_30cm']:.1f} | {len(r['unplaced'])} "
                 f"({r['groups']}) | "
                 f"{r['seconds_after_describing']:.0f} |")
  mean = {k: float(np.nanmean(v)) for k, v in cells.items()}
  lines.append(f"| mean over {len(results)} scenes | | {100 * mean['m']:.1f} | "
               f"{100 * mean['mc']:.1f} | {100 * mean['mp']:.1f} | {100 * mean['l']:.1f} | "
               f"{100 * mean['lc']:.1f} | {100 * mean['lp']:.1f} | {100 * mean['placed']:.1f} "
               "| | |")
  return lines


def free_space_table(out: pathlib.Path, count: int) -> list[str]:
  """Each scene at reconstruct's bar with and without the free-space check (same registrations)."""
  results = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
  results = [r for r in results if r["num_keypoints"] == count and
             "without_free_space" in r.get("at_bars", {})]
  if not results:
    return []
  lines = [f"The free-space check on and off ({count} keypoints, the same registrations): "
           "3DMatch / 3DLoMatch relative-pose recall, placed (%), unplaced scans (groups)", "",
           "| scene | with free space | placed | unplaced | without | placed | unplaced |",
           "|---|---|---|---|---|---|---|"]
  sums = {"on": [], "off": []}
  for r in results:
    on = r["at_bars"][f"{r['edge_probability']:g}"]
    off = r["at_bars"]["without_free_space"]
    cells = []
    for key, f in (("on", on), ("off", off)):
      sums[key].append((f["3dmatch"], f["3dlomatch"], f["placed_within_15deg_30cm"]))
      cells.append(f"{100 * f['3dmatch']:.1f} / {100 * f['3dlomatch']:.1f} | "
                   f"{100 * f['placed_within_15deg_30cm']:.1f} | {f['unplaced']} ({f['groups']})")
    lines.append(f"| {r['scene']} | " + " | ".join(cells) + " |")
  mean = {k: np.mean(v, axis=0) * 100 for k, v in sums.items()}
  lines.append(f"| mean over {len(results)} scenes | " + " | ".join(
      f"{m[0]:.1f} / {m[1]:.1f} | {m[2]:.1f} | " for m in (mean["on"], mean["off"])) + "|")
  return lines


def bar_table(out: pathlib.Path, count: int) -> list[str]:
  """3DMatch / 3DLoMatch recall and the placed share (%) of each scene re-solved at each bar."""
  results = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
  results = [r for r in results if r["num_keypoints"] == count and "at_bars" in r]
  if not results:
    return []
  bars = sorted({float(b) for r in results for b in r["at_bars"] if b != "without_free_space"})
  lines = [f"The same registrations re-solved at each edge bar ({count} keypoints): 3DMatch / "
           "3DLoMatch relative-pose recall / placed (%)", "",
           "| scene | " + " | ".join(f"{b:g}" for b in bars) + " |", "|---|" + "---|" * len(bars)]
  sums = {b: [] for b in bars}
  for r in results:
    cells = []
    for b in bars:
      f = r["at_bars"].get(f"{b:g}")
      if f is None:
        cells.append("")
        continue
      sums[b].append((f["3dmatch"], f["3dlomatch"], f["placed_within_15deg_30cm"]))
      cells.append(f"{100 * f['3dmatch']:.1f} / {100 * f['3dlomatch']:.1f} / "
                   f"{100 * f['placed_within_15deg_30cm']:.1f}")
    lines.append(f"| {r['scene']} | " + " | ".join(cells) + " |")
  means = [" / ".join(f"{100 * v:.1f}" for v in np.mean(sums[b], axis=0)) if sums[b] else ""
           for b in bars]
  lines.append(f"| mean over {len(results)} scenes | " + " | ".join(means) + " |")
  return lines


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--data", type=pathlib.Path, default=DATA)
  parser.add_argument("--cache_dir", type=pathlib.Path, default=None)
  parser.add_argument("--work", type=pathlib.Path, default=pathlib.Path("/tmp/scenes_layout"),
                      help="where the benchmark layout (symbolic links) goes")
  parser.add_argument("--out", type=pathlib.Path, default=OUT)
  parser.add_argument("--rows_dir", type=pathlib.Path, nargs="+",
                      default=[REPO / "benchmarks" / "evaluation" / "six_scenes"],
                      help="six_scenes.py rows folders for the pairwise SC2 column, the first "
                           "holding a scene's run first (default the committed rows; another "
                           "folder, e.g. of a `six_scenes.py --runs default:sc2 --num_keypoints "
                           "250 --rows_dir DIR` run, for scenes whose rows are not committed)")
  parser.add_argument("--scenes", default=None)
  parser.add_argument("--num_keypoints", type=int, default=250)
  parser.add_argument("--pairs", default="auto", choices=("auto", "all"))
  parser.add_argument("--edge_probability", type=float, default=None,
                      help="reconstruct's min_probability (default scene.EDGE_PROBABILITY); each "
                           f"scene is also re-solved at {', '.join(map(str, BARS))} (at_bars)")
  parser.add_argument("--overwrite", action="store_true")
  parser.add_argument("--table_only", action="store_true")
  args = parser.parse_args()
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")  # an entry point
  if not args.table_only:
    # pylint: disable=g-import-not-at-top
    from spinnet_jax import files
    from spinnet_jax.datasets import threedmatch
    layout = threedmatch.layout_from_predator(args.data / "test_2p5cm", args.data / "benchmarks",
                                              args.work)
    scenes = args.scenes.split(",") if args.scenes else sorted(
        p.name for p in (args.data / "test_2p5cm").iterdir() if p.is_dir())
    for scene in scenes:
      path = args.out / f"{scene}.json"
      if path.exists() and not args.overwrite:
        print(f"{path}: exists, kept (--overwrite to redo)")
        continue
      files.write_json(path, run_scene(scene, args, layout), indent=1)
      print(f"{scene}: -> {path}", flush=True)
  print("\n".join(table(args.out, args.rows_dir, args.num_keypoints)))
  print()
  print("\n".join(bar_table(args.out, args.num_keypoints)))
  print()
  print("\n".join(free_space_table(args.out, args.num_keypoints)))
  print()
  print("\n".join(edge_table(args.out, args.num_keypoints)))


if __name__ == "__main__":
  main()
