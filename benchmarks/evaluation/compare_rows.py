"""Compares a scene's rows from another description with the committed ones, run by run.

  python benchmarks/evaluation/compare_rows.py results/redescribed/merged/<scene>.json.gz \\
      [--against OTHER.json.gz]

For each run: how many pairs differ, and the registered count in each file. Two rows are equal
when every field is equal, floats to 1e-5 relative (the rows keep six significant digits). Not
compared: the timings, the verdict's probability, the estimate, the free-space share and the
`estimator` figure, which the earlier rows lack. `--against` names another rows file to compare
with; by default it is the committed file of the same scene in six_scenes/.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

# pylint: disable=wrong-import-position
import six_scenes  # noqa: E402

IGNORED_FIELDS = frozenset({"estimate_s", "verdict_probability", six_scenes.ESTIMATE, "search"})
IGNORED_FIGURES = frozenset({"free_space_share", "estimator"})


def same(a, b) -> bool:
  """Equal as the rows keep them: floats to 1e-5 relative, NaN equal to NaN, figures by key."""
  if isinstance(a, dict) and isinstance(b, dict):
    return all(same(a.get(k), b.get(k)) for k in (set(a) | set(b)) - IGNORED_FIGURES)
  if isinstance(a, float) and isinstance(b, float):
    if math.isnan(a) or math.isnan(b):
      return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= 1e-5 * max(abs(a), abs(b))
  return a == b


def compare(old: dict, new: dict) -> list[tuple[str, int, int, int, int]]:
  """(run, pairs, pairs that differ, registered in old, registered in new) for each run."""
  if set(old) != set(new):
    raise ValueError(f"the files hold different runs: {sorted(set(old) ^ set(new))}")
  out = []
  for key in new:
    rows_old, rows_new = six_scenes.expand(old[key]), six_scenes.expand(new[key])
    if [(r["source"], r["target"]) for r in rows_old] != [(r["source"], r["target"])
                                                          for r in rows_new]:
      raise ValueError(f"{key}: the files hold different pairs or orders")
    differ = sum(not all(same(a.get(k), b.get(k)) for k in (set(a) | set(b)) - IGNORED_FIELDS)
                 for a, b in zip(rows_old, rows_new))
    registered = [sum(bool(r.get("registered")) for r in rows) for rows in (rows_old, rows_new)]
    out.append((key, len(rows_new), differ, *registered))
  return out


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("rows", type=pathlib.Path, help="a scene's rows file (six_scenes.py format)")
  parser.add_argument("--against", type=pathlib.Path, default=None,
                      help="the rows to compare with (default: six_scenes/<scene>.json.gz)")
  args = parser.parse_args()
  new = six_scenes.read_rows(args.rows)
  against = args.against or six_scenes.rows_path(six_scenes.ROWS, new["scene"])
  print(f"{new['scene']}: {args.rows} against {against}")
  for key, pairs, differ, reg_old, reg_new in compare(six_scenes.read_rows(against)["runs"],
                                                     new["runs"]):
    print(f"{key:32s} {pairs:4d} pairs, {differ:3d} differ, registered {reg_old} -> {reg_new}")


if __name__ == "__main__":
  main()
