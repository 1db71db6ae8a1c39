"""benchmarks/registration/free_space_rows.py: one share per committed row, resumable."""

from __future__ import annotations

import gzip
import json
import pathlib
import sys

import numpy as np
import pytest
from helpers import load_file

REPO = pathlib.Path(__file__).resolve().parents[2]


def _script():
  sys.path.insert(0, str(REPO / "benchmarks" / "evaluation"))
  return load_file(REPO / "benchmarks" / "registration" / "free_space_rows.py")


def test_a_right_transform_has_little_free_space_and_a_wall_swap_much(shared_dir, tmp_path,
                                                                      monkeypatch):
  script = _script()
  scene = "7-scenes-redkitchen"
  data = shared_dir / "data" / "3dmatch" / "test_2p5cm"
  files = {n: np.load(data / scene / f"{n}.npz") for n in ("cloud_bin_0", "cloud_bin_1")}
  truth = (np.linalg.inv(files["cloud_bin_1"]["pose_fragment_to_scene"]) @
           files["cloud_bin_0"]["pose_fragment_to_scene"])  # fragment 0 into 1
  # 90 deg about the camera's y axis through the source's centre: its walls cross the room
  # (measured: 0.27 of its points in the target's free space, 0.012 for the truth).
  centre = files["cloud_bin_0"]["points"].mean(axis=0)
  turn = np.eye(4)
  turn[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
  turn[:3, 3] = centre - turn[:3, :3] @ centre
  pairs = [{"source": "cloud_bin_0", "target": "cloud_bin_1",
            "estimated_transform": truth.ravel().tolist()},
           {"source": "cloud_bin_0", "target": "cloud_bin_1",
            "estimated_transform": (truth @ turn).ravel().tolist(), "failed": True},
           {"source": "cloud_bin_0", "target": "cloud_bin_1"}]  # no transform: no share
  results = tmp_path / "results" / scene
  results.mkdir(parents=True)
  key = "3dmatch/default:sc2/250"
  (results / "3dmatch_default_sc2_250.json").write_text(json.dumps({"pairs": pairs}))
  rows = tmp_path / "rows"
  rows.mkdir()
  with gzip.open(rows / f"{scene}.json.gz", "wt") as f:
    json.dump({"scene": scene, "runs": {key: {"columns": ["source"], "rows": [[0]] * 3}}}, f)
  out = tmp_path / "shares"
  argv = ["free_space_rows.py", "--results", str(tmp_path / "results"), "--rows_dir", str(rows),
          "--data", str(data), "--out_dir", str(out)]
  monkeypatch.setattr(sys, "argv", argv)
  script.main()
  written = script.read(script.output_path(out, scene))["runs"][key]
  assert written[2] is None
  assert written[0] < 0.05 < 0.2 < written[1], written
  # A second run finds the run in the file and measures nothing again.
  monkeypatch.setattr(script, "shares_of_run", lambda *a: (_ for _ in ()).throw(AssertionError))
  script.main()
  # Rows that do not line up with the committed run are refused.
  (results / "3dmatch_default_sc2_250.json").write_text(json.dumps({"pairs": pairs[:2]}))
  script.output_path(out, scene).unlink()
  with pytest.raises(SystemExit, match="not the same run"):
    script.main()


def test_rows_that_keep_the_estimate_need_no_results_and_give_the_same_shares(
    shared_dir, tmp_path, monkeypatch):
  script = _script()
  import six_scenes  # pylint: disable=g-import-not-at-top  (on the path _script() adds)
  scene = "7-scenes-redkitchen"
  data = shared_dir / "data" / "3dmatch" / "test_2p5cm"
  files = {n: np.load(data / scene / f"{n}.npz") for n in ("cloud_bin_0", "cloud_bin_1")}
  truth = (np.linalg.inv(files["cloud_bin_1"]["pose_fragment_to_scene"]) @
           files["cloud_bin_0"]["pose_fragment_to_scene"])
  # The runner's rounding (8 decimals), so the rows' values are the results' values.
  estimate = truth.round(8).ravel().tolist()
  pairs = [{"source": "cloud_bin_0", "target": "cloud_bin_1", "estimated_transform": estimate},
           {"source": "cloud_bin_0", "target": "cloud_bin_1", "failed": True}]
  key = "3dmatch/default:sc2/250"
  compacted = six_scenes.compact({"pairs": pairs, "scenes": {scene: {"pairs": 2}}}, scene)
  expanded = six_scenes.expand(compacted)
  assert expanded[0]["estimated_transform"] == estimate  # kept to the bit
  assert "estimated_transform" not in expanded[1]
  with pytest.raises(ValueError, match="rigid 4 x 4"):
    six_scenes.compact({"pairs": [{"estimated_transform": [1.0] * 16}], "scenes": {scene: {}}},
                       scene)
  rows = tmp_path / "rows"
  rows.mkdir()
  with gzip.open(rows / f"{scene}.json.gz", "wt") as f:
    json.dump({"scene": scene, "runs": {key: compacted}}, f)
  # From the rows alone ...
  monkeypatch.setattr(sys, "argv", ["free_space_rows.py", "--rows_dir", str(rows), "--data",
                                    str(data), "--out_dir", str(tmp_path / "from_rows")])
  script.main()
  written = script.read(script.output_path(tmp_path / "from_rows", scene))
  from_rows = written["runs"][key]
  # The shares name the rows they were measured on (fit_verdict.py refuses stale ones).
  assert written["fingerprints"][key] == script.fingerprint(expanded)
  # ... and from full results, as before the rows kept the estimate.
  results = tmp_path / "results" / scene
  results.mkdir(parents=True)
  (results / "3dmatch_default_sc2_250.json").write_text(json.dumps({"pairs": pairs}))
  old_rows = tmp_path / "old_rows"
  old_rows.mkdir()
  with gzip.open(old_rows / f"{scene}.json.gz", "wt") as f:
    json.dump({"scene": scene, "runs": {key: {"columns": ["source"], "rows": [[0]] * 2}}}, f)
  argv = ["free_space_rows.py", "--rows_dir", str(old_rows), "--data", str(data)]
  monkeypatch.setattr(sys, "argv", argv + ["--out_dir", str(tmp_path / "none")])
  with pytest.raises(SystemExit, match="pass --results"):
    script.main()
  monkeypatch.setattr(sys, "argv", argv + ["--out_dir", str(tmp_path / "from_results"),
                                           "--results", str(tmp_path / "results")])
  script.main()
  from_results = script.read(script.output_path(tmp_path / "from_results", scene))["runs"][key]
  assert from_rows == from_results
  assert from_rows[0] < 0.05 and from_rows[1] is None
