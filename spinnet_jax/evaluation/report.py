"""What a run of the evaluation protocols shows: the side-by-side table, its legend, JSON, plots.

`format_table` prints one or more `spinnet_jax.evaluation.runner.evaluate` results on the same pairs
side by side (per scene, the mean, and the std over scenes where there are enough of them), says
whether the descriptors were computed or read from the cache, explains each column with this
run's thresholds, and, for the default synthetic benchmark, the range a correct installation gets.
`write_json` stores a result; `plot_curves` draws the paper's Figure 4 (FMR over tau_1 and tau_2)
with matplotlib's object API (no pyplot state, no backend switch). `compare_pairs` and
`format_comparison` set two results on the same pairs against each other pair by pair (what a
change of precision or weights costs: FMR/IR/RR, inlier-ratio differences, changed verdicts).
"""

from __future__ import annotations

import json
import pathlib
from typing import Optional

import numpy as np

from spinnet_jax.errors import InputError

_COLUMNS = (("FMR", "FMR %"), ("IR", "IR %"), ("RR", "RR %"), ("RTE_cm", "RTE cm"),
            ("RRE_deg", "RRE deg"))
_PERCENT = {"FMR", "IR", "RR"}
# A standard deviation over fewer scenes says nothing a reader can use.
MIN_SCENES_FOR_STD = 3
# What a correct installation gets on the default synthetic benchmark (`python evaluate.py`: two
# rooms, 250 keypoints, 50,000 RANSAC iterations), printed under the table so that a first run
# can be judged: {descriptor: {column: (low, high)}} with FMR, IR and RR in percent, the range
# over the seeds below and 1 and 2 threads each (`python
# benchmarks/evaluation/synthetic_expected.py`, 2026-12-17). Re-measured 2026-12-21 on 1 thread
# with the RANSAC exit rule of open3d 0.15+ (`ransac_rules.CURRENT`): the same RR ranges, and
# FMR and IR (which RANSAC does not touch) inside these. Only measured figures go here, and only
# for the seeds they were measured at.
SYNTHETIC_EXPECTED_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)
SYNTHETIC_EXPECTED_THREADS = "1 and 2 threads"
# Which descriptors those figures were measured with: the released 3DMatch weights (the digest of
# their variables and preset, the third field of `spinnet_backend`'s identity) and FPFH at the
# 3dmatch preset's radius. A trained or fine-tuned model has other weights and gets no
# "Expected" line: its figures were never measured, and the released ones would mislead.
SYNTHETIC_EXPECTED_DESCRIPTORS: dict[str, str] = {
    "spinnet": "56e16bc4175aec0f",  # official 3DMatch_best.pkl, 3dmatch preset
    "fpfh": "fpfh:r=0.3",
}
SYNTHETIC_EXPECTED: dict[str, dict[str, tuple[float, float]]] = {
    "spinnet": {"FMR": (75.0, 100.0), "IR": (10.3, 23.1), "RR": (75.0, 100.0)},
    "fpfh": {"FMR": (0.0, 75.0), "IR": (2.4, 5.9), "RR": (16.7, 83.3)},
}


def _label(results: dict) -> str:
  p = results["protocol"]
  return p.get("descriptor_label") or p["descriptor"]


def format_table(results) -> str:
  """The per-scene table of the paper (FMR, IR, RR in percent), descriptors side by side.

  Args:
    results: one `evaluate` result, or a list of them on the same pairs (one per descriptor).

  Returns:
    The table, a line on where the descriptors came from (computed or the cache), and a legend
    of the columns with their thresholds.
  """
  runs = [results] if isinstance(results, dict) else list(results)
  columns = [[c for c in _COLUMNS if c[0] in r["mean"]] for r in runs]
  scenes = list(runs[0]["scenes"])
  width = max([len(s) for s in scenes] + [10])
  groups = ["  ".join(f"{title:>8}" for _, title in cols) for cols in columns]
  head = f"{'scene':<{width}}  {'pairs':>5}    " + "    ".join(groups)
  labels = f"{'':<{width}}  {'':>5}    " + "    ".join(
      f"{_label(r)[:len(g)]:<{len(g)}}" for r, g in zip(runs, groups))
  lines = [labels.rstrip(), head, "-" * len(head)]

  def fmt(summary, key):
    value = summary.get(key)
    if value is None:
      return f"{'-':>8}"
    return f"{100 * value:8.1f}" if key in _PERCENT else f"{value:8.2f}"

  def row(name, pairs, pick):
    return f"{name:<{width}}  {pairs:>5}    " + "    ".join(
        "  ".join(fmt(pick(r), key) for key, _ in cols) for r, cols in zip(runs, columns))

  for scene in scenes:
    lines.append(row(scene, runs[0]["scenes"][scene]["pairs"], lambda r, s=scene: r["scenes"][s]))
  lines.append("-" * len(head))
  total = sum(s["pairs"] for s in runs[0]["scenes"].values())
  lines.append(row("mean", total, lambda r: r["mean"]))
  if len(scenes) >= MIN_SCENES_FOR_STD:
    lines.append(row("std", "", lambda r: r["std"]))
  lines.extend(_partial_means(runs, len(scenes)))
  lines.extend(_provenance(runs))
  lines.extend(legend(runs[0]["protocol"]))
  expected = _expected_lines(runs)
  lines.extend(expected)
  return "\n".join(lines)


def _partial_means(runs: list[dict], num_scenes: int) -> list[str]:
  """A line for every mean taken over fewer scenes than the table has ('-' marks the others)."""
  lines = []
  for r in runs:
    for key, value in r.get("mean_of_scenes_with_a_value", {}).items():
      count = r.get("mean_scenes", {}).get(key, 0)
      shown = f"{100 * value:.1f} %" if key in _PERCENT else f"{value:.2f}"
      lines.append(f"{_label(r)}: {key} mean nan, as the script prints it (a scene has no pair "
                   f"with IR > tau_2 to average); over the {count} of {num_scenes} scenes that "
                   f"have one: {shown}.")
    nan = [k for k, v in r["mean"].items() if v != v and k not in
           r.get("mean_of_scenes_with_a_value", {})]
    for key in nan:
      lines.append(f"{_label(r)}: {key} mean nan, as the script prints it (no scene has a pair "
                   "with IR > tau_2 to average).")
    for key, count in r.get("mean_scenes", {}).items():
      if count < num_scenes and key not in r.get("mean_of_scenes_with_a_value", {}):
        why = ("no pair with IR > tau_2 to average, the published rule" if key == "IR" else
               "no pair that counts for it")
        lines.append(f"{_label(r)}: {key} mean over the {count} of {num_scenes} scenes that have "
                     f"one ('-': {why}).")
  return lines


def _provenance(runs: list[dict]) -> list[str]:
  """Where each descriptor's numbers came from: computed now (with the time) or the cache."""
  out = []
  for r in runs:
    t = r.get("timing", {})
    cached, total = t.get("cached_fragments", 0), t.get("fragments", 0)
    if total and cached == total:
      how = (f"all {total} fragments from the descriptor cache (--nocache recomputes); "
             f"{t['describe_s']:.1f} s was reading, not describing")
    elif cached:
      how = (f"{cached} of {total} fragments from the descriptor cache, the rest described; "
             f"{t['describe_s']:.1f} s in all")
    else:
      how = f"{total} fragments described in {t.get('describe_s', 0):.1f} s"
    precision = r["protocol"].get("precision")
    out.append(f"{_label(r)}: {how}" + (f" ({precision} network)" if precision else ""))
  return out


def legend(protocol: dict) -> list[str]:
  """What the columns mean, with the thresholds of this run."""
  lines = [
      f"FMR: feature matching recall, the share of pairs whose IR exceeds tau_2 = "
      f"{protocol['tau_2']:g} (higher is better).",
      f"IR: inlier ratio, the share of mutual matches within tau_1 = {protocol['tau_1']:g} m of "
      f"each other under the true transform ({protocol['num_keypoints']} keypoints per fragment)."]
  if protocol.get("register") and protocol.get("success_criterion") == "rmse":
    lines.append(f"RR: registration recall, the share of pairs RANSAC registers with an RMSE "
                 f"under {protocol['rmse_threshold']:g} m (gt.info).")
  elif protocol.get("register"):
    lines.append(f"RR: registration recall, the share of pairs with RTE < "
                 f"{protocol['max_rte']:g} m and RRE < {protocol['max_rre']:g} deg.")
  if protocol.get("register"):
    lines.append("RTE / RRE: translation (cm) and rotation (deg) error of the registered pairs "
                 "(lower is better).")
  return lines


def _expected_lines(runs: list[dict]) -> list[str]:
  """The measured range of the default synthetic run, where this run is one (not a partial one)."""
  p = runs[0]["protocol"]
  default = (p.get("dataset") == "synthetic" and p.get("num_keypoints") == 250 and
             p.get("register") and p.get("ransac_iterations") == 50_000 and
             len(p.get("scenes", ())) == 2 and p.get("scale", 1.0) == 1.0 and
             "--keypoints" not in p.get("keypoint_source", "random:250"))
  if not default:
    return []
  if p.get("seed", 0) not in SYNTHETIC_EXPECTED_SEEDS:
    return []
  *first, last = map(str, SYNTHETIC_EXPECTED_SEEDS)
  seeds = f"{', '.join(first)} and {last}" if first else last
  out = []
  for r in runs:
    identity = r["protocol"]["descriptor"]
    kind = identity.split(":")[0]
    if not _measured_descriptor(kind, identity):
      continue
    ranges = SYNTHETIC_EXPECTED.get(kind)
    # The ranges were measured in float32; another precision has not been measured here.
    if ranges and r["protocol"].get("precision", "float32") == "float32":
      figures = ", ".join(f"{k} {lo:g}{'' if lo == hi else f'-{hi:g}'}"
                          f"{' %' if k in _PERCENT else ''}" for k, (lo, hi) in ranges.items())
      out.append(f"Expected for {_label(r)} here (measured at seeds {seeds}, "
                 f"{SYNTHETIC_EXPECTED_THREADS}): {figures}.")
  return out


def _measured_descriptor(kind: str, identity: str) -> bool:
  """Whether `identity` is the descriptor the expected figures were measured with."""
  measured = SYNTHETIC_EXPECTED_DESCRIPTORS.get(kind)
  if measured is None:
    return False
  if kind == "spinnet":
    fields = identity.split("|")
    return len(fields) > 2 and fields[2] == measured
  return identity == measured


def write_json(results: dict, path) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(results, indent=1, default=_json_default))
  return path


def _json_default(value):
  if isinstance(value, (np.floating, np.integer, np.bool_)):
    return value.item()
  if isinstance(value, np.ndarray):
    return value.tolist()
  return str(value)


def plot_curves(results_list: list[dict], directory, labels: Optional[list[str]] = None) -> list:
  """FMR over tau_1 and over tau_2 (the paper's Figure 4) as PNGs; one line per result."""
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top  (no pyplot state)
  directory = pathlib.Path(directory)
  directory.mkdir(parents=True, exist_ok=True)
  labels = labels or [r["protocol"].get("descriptor_label", r["protocol"]["descriptor"])
                      for r in results_list]
  written = []
  for axis, fixed, fixed_name in (("tau_1", "tau_2", "inlier ratio threshold"),
                                  ("tau_2", "tau_1", "inlier distance threshold")):
    fig = Figure(figsize=(5, 4))
    ax = fig.add_subplot()
    for results, label in zip(results_list, labels):
      curves = results["overall"]["curves"]
      ax.plot(curves[axis], curves[f"fmr_over_{axis}"], marker="o", markersize=3, label=label)
    p = results_list[0]["protocol"]
    ax.set_xlabel("inlier distance threshold tau_1 (m)" if axis == "tau_1"
                  else "inlier ratio threshold tau_2")
    ax.set_ylabel("feature matching recall")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{p['dataset']}: FMR over {axis} ({fixed_name} {fixed} = {p[fixed]})",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    path = directory / f"fmr_over_{axis}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    written.append(path)
  return written


# Protocol entries that may differ between two results compared pair by pair: what is compared.
_COMPARED = {"descriptor", "descriptor_label", "precision"}


def _pair_name(row: dict) -> str:
  return f"{row['scene']}/{row['source']}-{row['target']}"


def compare_pairs(a: dict, b: dict) -> dict:
  """Two `evaluate` results on the same pairs, set against each other pair by pair.

  Args:
    a: the reference result (e.g. the float32 run).
    b: the result under test (e.g. the bfloat16 run).

  Returns:
    {"labels", "metrics": {name: (a, b)} for FMR, IR, RR over all pairs and their means over
    scenes, "ir_differences": (b - a) per pair, "pair_names", "fmr_changed" and "rr_changed":
    the pairs whose verdict differs (name, a's and b's inlier ratio and verdict),
    "protocol_differences": protocol entries other than the descriptor that differ}.

  Raises:
    ValueError: the two results are not on the same pairs.
  """
  rows_a, rows_b = a["pairs"], b["pairs"]
  names_a, names_b = [_pair_name(r) for r in rows_a], [_pair_name(r) for r in rows_b]
  if names_a != names_b:
    only = sorted(set(names_a) ^ set(names_b))
    raise InputError(f"The results are not on the same pairs ({len(names_a)} and "
                     f"{len(names_b)} pairs; first differences: {only[:3] or 'the order'}); "
                     "compare runs of one data set, --max_pairs and --scenes.")
  labels = (_label(a), _label(b))
  metrics = {}
  for where in ("overall", "mean"):
    for name in ("FMR", "IR", "RR"):
      if name in a[where] and name in b[where]:
        metrics[f"{name} ({'all pairs' if where == 'overall' else 'mean of scenes'})"] = (
            a[where][name], b[where][name])
  changed = {}
  for verdict in ("matched", "registered"):
    changed[verdict] = [
        {"pair": name, "ir": (ra["inlier_ratio"], rb["inlier_ratio"]),
         verdict: (ra[verdict], rb[verdict])}
        for name, ra, rb in zip(names_a, rows_a, rows_b)
        if verdict in ra and verdict in rb and ra[verdict] != rb[verdict]]
  protocol_a, protocol_b = a["protocol"], b["protocol"]
  differences = sorted(k for k in set(protocol_a) | set(protocol_b)
                       if k not in _COMPARED and protocol_a.get(k) != protocol_b.get(k))
  return {"labels": labels, "metrics": metrics, "pair_names": names_a,
          "ir_differences": [rb["inlier_ratio"] - ra["inlier_ratio"]
                             for ra, rb in zip(rows_a, rows_b)],
          "fmr_changed": changed["matched"], "rr_changed": changed["registered"],
          "protocol_differences": differences}


def format_comparison(comparison: dict, top: int = 5) -> str:
  """`compare_pairs`' figures as text: metrics side by side, IR differences, changed verdicts."""
  label_a, label_b = comparison["labels"]
  width = max(len(label_a), len(label_b), 10)
  lines = [f"{'':<26}  {label_a:>{width}}  {label_b:>{width}}  {'difference':>10}"]
  for name, (x, y) in comparison["metrics"].items():
    lines.append(f"{name + ' %':<26}  {100 * x:>{width}.2f}  {100 * y:>{width}.2f}  "
                 f"{100 * (y - x):>+10.2f}")
  diffs = np.asarray(comparison["ir_differences"], np.float64)
  pairs = len(diffs)
  if pairs:
    worst = np.argsort(-np.abs(diffs))[:top]
    lines.append(f"Inlier ratio in points, second minus first, over {pairs} pairs: mean "
                 f"{100 * diffs.mean():+.3f}, mean |difference| {100 * np.abs(diffs).mean():.3f}, "
                 f"largest {100 * np.abs(diffs).max():.3f} ({comparison['pair_names'][worst[0]]}); "
                 f"unchanged on {int(np.sum(diffs == 0))} of {pairs} pairs.")
    lines.append("Largest differences: " + ", ".join(
        f"{comparison['pair_names'][i]} {100 * diffs[i]:+.2f}" for i in worst))
  for key, what in (("fmr_changed", "FMR verdict (IR > tau_2)"),
                    ("rr_changed", "registration verdict")):
    changed = comparison[key]
    lines.append(f"Pairs whose {what} changed: {len(changed)} of {pairs}" + (
        ": " + ", ".join(f"{c['pair']} (IR {100 * c['ir'][0]:.2f} -> {100 * c['ir'][1]:.2f} %)"
                         for c in changed) if changed else "."))
  if comparison["protocol_differences"]:
    lines.append("Warning: the protocols also differ in " +
                 ", ".join(comparison["protocol_differences"]) + "; the comparison mixes causes.")
  return "\n".join(lines)
