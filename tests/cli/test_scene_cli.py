"""`spinnet-register --scene`: what it writes (poses as JSON and as 3DMatch's .log, the merged
cloud, the picture) and its exit status when a scene falls apart."""

from __future__ import annotations

import json

import numpy as np
import pytest

import spinnet_jax
from spinnet_jax.cli import register as cli
from spinnet_jax.registration.scene import SceneEdge, SceneResult


def _result(names, unplaced=()):
  placed = [n for n in names if n not in unplaced]
  poses = {}
  for k, name in enumerate(placed):
    pose = np.eye(4)
    pose[:3, 3] = [0.5 * k, 0.0, 0.0]
    poses[name] = pose
  edges = [SceneEdge(placed[1], placed[0], np.linalg.inv(poses[placed[0]]) @ poses[placed[1]],
                     0.97, True, "tree"),
           SceneEdge(names[-1], placed[0], np.eye(4), 0.1, False, "likely wrong (probability "
                                                                    "0.10)")]
  groups = [placed] + ([list(unplaced)] if unplaced else [])
  return SceneResult(poses, placed[0], groups, [poses] + ([{}] if unplaced else []),
                     list(unplaced), edges, "every pair of 3 scans",
                     {"describe": 1.0, "candidates": 0.0, "register": 2.0, "graph": 0.1})


@pytest.fixture
def scans(tmp_path):
  rng = np.random.default_rng(0)
  paths = []
  for k in range(3):
    path = tmp_path / "scans" / f"cloud_bin_{k}.npy"
    path.parent.mkdir(exist_ok=True)
    np.save(path, rng.uniform(0, 3, (4000, 3)))
    paths.append(path)
  return paths


def test_scene_writes_poses_merged_cloud_and_picture(scans, tmp_path, monkeypatch, capsys):
  names = [str(p) for p in scans]
  seen = {}
  monkeypatch.setattr(cli, "_load_model", lambda args: type(
      "M", (), {"preset": spinnet_jax.get_preset("3dmatch")}))
  monkeypatch.setattr(spinnet_jax, "reconstruct",
                      lambda clouds, **kw: seen.update(clouds=clouds, **kw) or _result(names))
  monkeypatch.setattr(cli, "quiet_startup_noise", lambda: None)
  monkeypatch.setattr(cli, "plain_log_lines", lambda verbose: None)
  out = tmp_path / "out"
  code = cli.main(["--scene", str(tmp_path / "scans" / "*.npy"), "--out", str(out / "poses.json"),
                   "--merged", str(out / "scene.ply"), "--plot", str(out / "scene.png"),
                   "--keypoints", "random:250"])
  assert code == 0, capsys.readouterr()
  assert list(seen["clouds"]) == names and seen["keypoints"] == "random:250"
  assert "min_probability" not in seen  # reconstruct's own default
  assert seen["free_space"] is True
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  merged = o3d.io.read_point_cloud(str(out / "scene.ply"))
  assert len(merged.points) > 1000  # three 3 m scans thinned to 2.5 cm, one colour each
  assert len(np.unique(np.asarray(merged.colors).round(3), axis=0)) == 3
  assert (out / "scene.png").stat().st_size > 5000
  printed = capsys.readouterr().out
  assert "3 of 3 scans placed" in printed and "1 likely wrong" in printed
  # Poses in the files' units: the scene ran in metres, the files are in centimetres.
  assert cli.main(["--scene", *names, "--out", str(out / "cm.json"), "--units", "cm"]) == 0
  written = json.loads((out / "cm.json").read_text())
  assert written["units"] == "cm" and written["reference"] == names[0]
  assert written["poses"][names[1]][0][3] == pytest.approx(50.0)  # 0.5 m
  assert written["edges"][1]["why"].startswith("likely wrong") and not written["edges"][1]["used"]
  # 3DMatch's .log layout: "i j N" and the matrix mapping scan j into scan i.
  assert cli.main(["--scene", *names, "--out", str(out / "poses.log")]) == 0
  lines = (out / "poses.log").read_text().splitlines()
  assert lines[0].split() == ["0", "1", "3"] and len(lines) == 3 * 5
  matrix = np.array([[float(v) for v in line.split()] for line in lines[1:5]])
  np.testing.assert_allclose(matrix[:3, 3], [0.5, 0.0, 0.0])
  assert cli.main(["--scene", *names, "--edge_probability", "0.6"]) == 0
  assert seen["min_probability"] == 0.6
  assert cli.main(["--scene", *names, "--no_free_space"]) == 0
  assert seen["free_space"] is False


def test_a_scene_that_falls_apart_exits_3_naming_the_unplaced(scans, monkeypatch, capsys):
  names = [str(p) for p in scans]
  monkeypatch.setattr(cli, "_load_model", lambda args: type(
      "M", (), {"preset": spinnet_jax.get_preset("3dmatch")}))
  monkeypatch.setattr(spinnet_jax, "reconstruct",
                      lambda clouds, **kw: _result(names, unplaced=(names[2],)))
  monkeypatch.setattr(cli, "quiet_startup_noise", lambda: None)
  monkeypatch.setattr(cli, "plain_log_lines", lambda verbose: None)
  assert cli.main(["--scene", *names]) == 3
  captured = capsys.readouterr()
  assert "2 of 3 scans placed" in captured.out and "group 2" in captured.out
  assert "1 scans are not placed (exit status 3)" in captured.err and names[2] in captured.err


@pytest.mark.parametrize("argv, message", [
    (["a.ply", "--scene", "b.ply"], "give no CLOUD"),
    (["--scene", "a.ply", "--pairs", "p.txt"], "give no --pairs"),
    (["a.ply", "b.ply", "--merged", "m.ply"], "--merged is for --scene"),
    (["a.ply", "b.ply", "--edge_probability", "0.9"], "--edge_probability is for --scene"),
    (["--scene", "a.ply", "--edge_probability", "1.5"], "give a probability from 0 to 1"),
])
def test_scene_command_line_errors(argv, message, capsys):
  with pytest.raises(SystemExit) as stop:
    cli.main(argv)
  assert stop.value.code == 2 and message in capsys.readouterr().err
