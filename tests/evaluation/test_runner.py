"""The protocol runner: numbers pinned by hand, the descriptor cache, outputs, and evaluate.py."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from spinnet_jax.evaluation import protocols, report, runner
from spinnet_jax.registration import metrics, verdict
from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset, RotatedDataset
from spinnet_jax.datasets import synthetic
from helpers import REPO_ROOT as REPO


def _transform(rotation=np.eye(3), translation=(0.0, 0.0, 0.0)):
  out = np.eye(4)
  out[:3, :3], out[:3, 3] = rotation, translation
  return out


SHIFT = _transform(translation=(1.0, 0.0, 0.0))
QUARTER_TURN = _transform(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
INFO = np.diag([10.0, 10.0, 10.0, 4.0, 4.0, 4.0])

# Fragment -> (keypoints, 1-D descriptors). Every fragment's cloud is its keypoints.
_SRC_A = np.array([[0, 0, 1], [1, 0, 2], [0, 1, 3], [1, 1, 1], [2, 0, 2], [0, 2, 1], [2, 2, 3],
                   [1, 2, 2]], dtype=float)
_TGT_B = metrics.transform_points(SHIFT, _SRC_A)
_TGT_B[6, 2] += 0.3  # match 6 is off by 0.3 m: an outlier at tau_1 = 0.1
_SRC_C = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 2]], dtype=float)
_TGT_D = np.array([metrics.transform_points(SHIFT, _SRC_C[1:2])[0] + [0, 0, 0.05],
                   [5, 5, 5], [6, 6, 6], [7, 7, 7]])
_SRC_E = np.array([[0, 0, 1], [1, 0, 1]], dtype=float)
_TGT_F = metrics.transform_points(QUARTER_TURN, _SRC_E) + [0, 0, 1.0]
FRAGMENTS = {
    ("s1", "a"): (_SRC_A, np.arange(8.0) * 10),
    ("s1", "b"): (_TGT_B, np.arange(8.0) * 10 + 0.1),
    # Every c descriptor's nearest d is d0 = 5.1, whose nearest c is c1 = 10: one mutual match.
    ("s1", "c"): (_SRC_C, np.array([0.0, 10, 20, 30])),
    ("s1", "d"): (_TGT_D, np.array([5.1, 100, 200, 300])),
    ("s2", "e"): (_SRC_E, np.array([0.0, 10])),
    ("s2", "f"): (_TGT_F, np.array([0.2, 10.3])),
}


class HandDataset(RegistrationDataset):
  name = "hand"

  def __init__(self):
    super().__init__([
        FragmentPair("s1", "a", "b", SHIFT, information=INFO),
        FragmentPair("s1", "c", "d", SHIFT, information=INFO),
        FragmentPair("s2", "e", "f", QUARTER_TURN, information=INFO),
    ])

  def load_points(self, key):
    return FRAGMENTS[key][0]

  def keypoints(self, key, points, num_keypoints):
    return points


def _hand_backend(calls):
  lookup = {FRAGMENTS[k][0].tobytes(): FRAGMENTS[k][1] for k in FRAGMENTS}

  def describe(points, keypoints, seed):
    calls.append(seed)
    return lookup[np.asarray(keypoints).tobytes()][:, None]

  return runner.DescriptorBackend(identity="hand", describe=describe, name="hand")


def test_fmr_ir_rr_match_the_hand_computation(tmp_path):
  results = runner.evaluate(HandDataset(), _hand_backend([]),
                            protocols.Protocol(num_keypoints=10, ransac_distance=0.05))
  pairs = {(r["source"], r["target"]): r for r in results["pairs"]}
  # a->b: all 8 descriptors are mutual neighbours; 7 residuals are 0, one is 0.3 m: IR = 7/8.
  # RANSAC on 7 exact matches recovers the shift: RMSE 0, registered.
  assert pairs["a", "b"]["num_matches"] == 8 and pairs["a", "b"]["inlier_ratio"] == 7 / 8
  assert pairs["a", "b"]["rmse"] < 1e-6 and pairs["a", "b"]["registered"]
  # c->d: one mutual match (c1, d0) with residual 0.05 m: IR = 1. Under 3 matches RANSAC keeps
  # the identity: the error is the 1 m shift, RMSE = sqrt(10 * 1^2 / 10) = 1.
  assert pairs["c", "d"]["num_matches"] == 1 and pairs["c", "d"]["inlier_ratio"] == 1.0
  assert pairs["c", "d"]["rmse"] == pytest.approx(1.0) and not pairs["c", "d"]["registered"]
  # e->f: two matches, both 1 m off: IR = 0. Identity vs a quarter turn about z: the error's
  # quaternion vector is (0, 0, -sin 45 deg), RMSE = sqrt(4 * 0.5 / 10).
  assert pairs["e", "f"]["num_matches"] == 2 and pairs["e", "f"]["inlier_ratio"] == 0.0
  assert pairs["e", "f"]["rmse"] == pytest.approx(np.sqrt(0.2))
  s1, s2 = results["scenes"]["s1"], results["scenes"]["s2"]
  assert (s1["FMR"], s1["IR"], s1["RR"]) == (1.0, (7 / 8 + 1.0) / 2, 0.5)
  assert (s2["FMR"], s2["IR"], s2["RR"]) == (0.0, 0.0, 0.0)
  assert results["mean"]["FMR"] == 0.5 and results["std"]["FMR"] == 0.5
  assert results["mean"]["IR"] == pytest.approx(15 / 32)
  assert results["mean"]["RR"] == 0.25
  # c->d (one match) and e->f (two) leave RANSAC without a sample: a failed registration, as
  # `register` would raise, scored on the identity and judged by no verdict.
  assert "no consensus" in pairs["c", "d"]["failed"] and "no consensus" in pairs["e", "f"]["failed"]
  assert "verdict_probability" not in pairs["c", "d"] and "refined_rte" not in pairs["e", "f"]
  # A registered pair carries the verdict on its estimate (spinnet_jax.registration.verdict).
  row = pairs["a", "b"]
  assert "failed" not in row and 0.0 <= row["verdict_probability"] <= 1.0
  assert row["verdict_likely_correct"] == (
      row["verdict_probability"] >= verdict.likely_correct_threshold())
  assert row["verdict_figures"]["num_matches"] == row["num_matches"]
  # The free-space share, with each fragment's sensor at its origin as register measures it.
  assert 0.0 <= row["verdict_figures"]["free_space_share"] <= 1.0
  # The probability is the committed model's on exactly these figures.
  assert row["verdict_probability"] == pytest.approx(
      verdict.judge(row["verdict_figures"], "3dmatch").probability, abs=1e-12)
  # a->b's 7 exact matches agree with its estimate, which ICP leaves in place; the row carries
  # the errors of the transform the verdict is about (refined by ICP, as `register` returns it).
  figures = row["verdict_figures"]
  assert figures["num_inliers"] == 7 and figures["inlier_ratio"] == 7 / 8
  assert figures["icp_shift_voxels"] < 0.5
  assert {"refined_rre", "refined_rte"} <= set(row)
  assert pairs["a", "b"]["refined_rte"] == pytest.approx(pairs["a", "b"]["rte"], abs=0.01)
  assert results["overall"]["FMR"] == pytest.approx(2 / 3)
  # At tau_2 = 0.9 only c->d (IR 1) counts; at tau_1 = 0.04 pair c->d's 0.05 m residual fails.
  strict = runner.evaluate(HandDataset(), _hand_backend([]), protocols.Protocol(
      num_keypoints=10, tau_1=0.04, tau_2=0.9, register=False))
  assert strict["scenes"]["s1"]["FMR"] == 0.0 and "RR" not in strict["mean"]
  curves = results["overall"]["curves"]
  assert curves["fmr_over_tau_2"][curves["tau_2"].index(0.0)] == pytest.approx(2 / 3)
  assert curves["fmr_over_tau_1"][curves["tau_1"].index(0.04)] == pytest.approx(1 / 3)


def test_outputs_table_json_and_plots(tmp_path):
  results = runner.evaluate(HandDataset(), _hand_backend([]), protocols.Protocol(
      num_keypoints=10))
  table = report.format_table(results)
  assert "FMR %" in table and "RR %" in table
  assert [line.split()[0] for line in table.splitlines()[3:5]] == ["s1", "s2"]
  assert "mean" in table and "100.0" in table
  # Two scenes: a std row would be noise, so there is none; the legend names the thresholds.
  assert not any(line.startswith("std") for line in table.splitlines())
  assert "tau_1 = 0.1 m" in table and "RMSE under 0.2 m" in table
  path = report.write_json(results, tmp_path / "results.json")
  loaded = json.loads(path.read_text())
  assert loaded["protocol"]["tau_1"] == 0.1 and loaded["protocol"]["tau_2"] == 0.05
  assert loaded["protocol"]["matching"].startswith("mutual")
  assert len(loaded["pairs"]) == 3 and len(loaded["pairs"][0]["estimated_transform"]) == 16
  plots = report.plot_curves([results, results], tmp_path / "plots", labels=["x", "y"])
  assert [p.name for p in plots] == ["fmr_over_tau_1.png", "fmr_over_tau_2.png"]
  assert all(p.stat().st_size > 5000 for p in plots)


def test_descriptor_cache_makes_reruns_matching_only(tmp_path):
  calls = []
  first = runner.evaluate(HandDataset(), _hand_backend(calls), protocols.Protocol(
      num_keypoints=10), cache_dir=tmp_path)
  assert len(calls) == 6
  again = runner.evaluate(HandDataset(), _hand_backend(calls), protocols.Protocol(
      num_keypoints=10, tau_1=0.4), cache_dir=tmp_path)
  assert len(calls) == 6 and again["timing"]["cached_fragments"] == 6
  assert again["scenes"]["s1"]["IR"] == 1.0  # new threshold, same descriptors
  assert first["scenes"]["s1"]["IR"] < 1.0
  runner.evaluate(HandDataset(), _hand_backend(calls), protocols.Protocol(
      num_keypoints=10, seed=1), cache_dir=tmp_path)
  assert len(calls) == 12  # another seed draws other patches: described again


@pytest.fixture(scope="module")
def small_synthetic():
  return synthetic.SyntheticIndoor(synthetic.SyntheticConfig(num_scenes=1, image_size=(200, 150)),
                                   seed=1)


def test_rotation_leaves_fpfh_numbers_unchanged(small_synthetic):
  # FPFH with normals towards the sensor is invariant to rotations about the sensor, and the
  # rotated data set describes the same surface points: the protocol must give the same numbers.
  protocol = protocols.Protocol(num_keypoints=200, register=False)
  backend = runner.fpfh_backend(0.3)
  plain = runner.evaluate(small_synthetic, backend, protocol)
  rotated = runner.evaluate(RotatedDataset(small_synthetic, seed=2), backend, protocol)
  for a, b in zip(plain["pairs"], rotated["pairs"]):
    assert abs(a["num_matches"] - b["num_matches"]) <= max(3, 0.05 * a["num_matches"])
    assert b["inlier_ratio"] == pytest.approx(a["inlier_ratio"], abs=0.03)


def test_make_dataset_errors():
  with pytest.raises(ValueError, match="needs --data_dir"):
    runner.make_dataset("3dmatch")
  with pytest.raises(ValueError, match="Unknown dataset"):
    runner.make_dataset("modelnet")


def _evaluate_py(*args, home=None):
  env = dict(os.environ)
  if home is not None:
    env["SPINNET_JAX_HOME"] = str(home)
  return subprocess.run([sys.executable, str(REPO / "evaluate.py"), *map(str, args)], env=env,
                        capture_output=True, text=True, timeout=1200, cwd=REPO)


def test_evaluate_py_fpfh_on_synthetic(tmp_path):
  result = _evaluate_py("--descriptor", "fpfh", "--num_keypoints", "100", "--output",
                        tmp_path / "r.json", "--plots", tmp_path / "plots", "--nocache")
  assert result.returncode == 0, result.stderr[-3000:]
  assert "Protocol 'default': synthetic" in result.stderr and "tau_1 = 0.100 m" in result.stderr
  assert "FMR %" in result.stdout and "room_0_0" in result.stdout
  written = json.loads((tmp_path / "r.json").read_text())
  assert written["protocol"]["descriptor"].startswith("fpfh")
  assert all("verdict_probability" in row or "failed" in row for row in written["pairs"])
  assert any("verdict_probability" in row for row in written["pairs"])
  assert (tmp_path / "plots" / "fmr_over_tau_2.png").exists()


def test_the_results_say_which_precision_described_them():
  protocol = protocols.Protocol(num_keypoints=10, register=False)
  plain = runner.evaluate(HandDataset(), _hand_backend([]), protocol)
  assert "precision" not in plain["protocol"]  # a descriptor without that choice
  backend = dataclasses.replace(_hand_backend([]), identity="hand|bfloat16",
                                label="hand (bfloat16)", precision="bfloat16")
  results = runner.evaluate(HandDataset(), backend, protocol)
  assert results["protocol"]["precision"] == "bfloat16"
  assert "(bfloat16 network)" in report.format_table(results)
  # The per-pair rows a comparison of two precisions needs are in every result.
  assert {"scene", "source", "target", "inlier_ratio", "matched"} <= set(results["pairs"][0])


def test_adaptive_rounds_stop_at_the_first_verdict_above_the_stop(monkeypatch):
  """Protocol.keypoint_rounds: each pair tries the first 4, then 8 keypoints of its fragments and
  keeps the first round whose verdict probability reaches keypoint_stop (the failures go on)."""
  protocol = protocols.Protocol(num_keypoints=10, ransac_distance=0.05, keypoint_rounds=(4, 8))
  results = runner.evaluate(HandDataset(), _hand_backend([]), protocol)
  pairs = {(r["source"], r["target"]): r for r in results["pairs"]}
  for row in pairs.values():
    assert row["keypoint_rounds"] in ([4], [4, 8])
    last = row["keypoint_rounds"][-1]
    assert 0 < row["patches_described"] <= 2 * last
    # A pair stopped early only on a verdict at the stop or above.
    if last == 4:
      assert row["verdict_probability"] >= protocol.keypoint_stop
  assert {len(r["keypoint_rounds"]) for r in pairs.values()} <= {1, 2}
  with pytest.raises(ValueError, match="adaptive keypoints need"):
    protocols.make_protocol("published", HandDataset(), None, keypoint_rounds=(4, 8))
