"""The six-scene rows' tools: compare_rows.py (which pairs of two descriptions' rows differ) and
six_scenes.py --merge (a scene's rows written side by side, one file per benchmark, as one)."""

from __future__ import annotations

import copy
import gzip
import json
import pathlib
import subprocess
import sys

import pytest
from helpers import load_file

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(name="script")
def _script():
  return load_file(REPO / "benchmarks" / "evaluation" / "compare_rows.py")


def _run(rows):
  columns = ["source", "target", "registered", "rre", "estimate_s", "f.inlier_ratio",
             "f.free_space_share", "verdict_probability"]  # figures are read where it is
  return {"summary": {}, "columns": columns, "rows": rows}


def _runs():
  return {"3dmatch/default:sc2/250": _run([
      ["cloud_bin_0", "cloud_bin_1", True, 1.25, 0.5, 0.31, None, 0.9],
      ["cloud_bin_0", "cloud_bin_2", False, 97.5, 0.4, 0.02, None, 0.1],
      ["cloud_bin_1", "cloud_bin_2", True, 2.5, 0.3, 0.12, None, 0.8]])}


def test_rounding_timings_and_shares_do_not_count_and_every_other_change_does(script):
  old = _runs()
  new = copy.deepcopy(old)
  rows = new["3dmatch/default:sc2/250"]["rows"]
  rows[0][3] = 1.25 * (1 + 4e-6)        # below the sixth digit: rounding, not a difference
  rows[0][4], rows[0][6] = 9.0, 0.05    # a timing and a share the old rows lack
  assert script.compare(old, new) == [("3dmatch/default:sc2/250", 3, 0, 2, 2)]
  rows[1][2] = True                     # another verdict on one pair
  rows[2][5] = 0.13                     # another figure on another
  assert script.compare(old, new) == [("3dmatch/default:sc2/250", 3, 2, 2, 3)]


def test_rows_of_other_pairs_or_runs_are_refused(script):
  old = _runs()
  new = copy.deepcopy(old)
  new["3dmatch/default:sc2/250"]["rows"].reverse()
  with pytest.raises(ValueError, match="different pairs"):
    script.compare(old, new)
  with pytest.raises(ValueError, match="different runs"):
    script.compare(old, {"3dlomatch/default:sc2/250": old["3dmatch/default:sc2/250"]})


def _rows_file(path, scene, runs, seed=0):
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(gzip.compress(json.dumps({"scene": scene, "seed": seed, "runs": runs}).encode()))
  return path


def _merge(tmp_path, *paths):
  return subprocess.run(
      [sys.executable, str(REPO / "benchmarks" / "evaluation" / "six_scenes.py"), "--merge",
       *map(str, paths), "--rows_dir", str(tmp_path / "merged")],
      capture_output=True, text=True, check=False)


def test_merge_joins_one_scenes_benchmarks_and_refuses_what_does_not_belong_together(tmp_path):
  run = _runs()["3dmatch/default:sc2/250"]
  lo = copy.deepcopy(run)
  lo["rows"][0][3] = 33.0
  a = _rows_file(tmp_path / "a" / "s.json.gz", "s", {"3dmatch/default:sc2/250": run})
  b = _rows_file(tmp_path / "b" / "s.json.gz", "s", {"3dlomatch/default:sc2/250": lo,
                                                     "3dmatch/default:sc2/250": run})
  done = _merge(tmp_path, a, b)
  assert done.returncode == 0, done.stderr
  merged = json.loads(gzip.decompress((tmp_path / "merged" / "s.json.gz").read_bytes()))
  assert merged == {"scene": "s", "seed": 0, "runs": {"3dmatch/default:sc2/250": run,
                                                      "3dlomatch/default:sc2/250": lo}}
  other_scene = _rows_file(tmp_path / "c" / "t.json.gz", "t", {"3dlomatch/default:sc2/250": lo})
  other_seed = _rows_file(tmp_path / "d" / "s.json.gz", "s", {}, seed=1)
  clash = _rows_file(tmp_path / "e" / "s.json.gz", "s", {"3dmatch/default:sc2/250": lo})
  for path, says in ((other_scene, "different scenes"), (other_seed, "different scenes or seeds"),
                     (clash, "3dmatch/default:sc2/250 differs")):
    refused = _merge(tmp_path, a, path)
    assert refused.returncode != 0 and says in refused.stderr, refused.stderr
