"""register / register_many end to end, their verdict, and spinnet-register's many pairs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from spinnet_jax import api
from spinnet_jax.evaluation import runner
from spinnet_jax.registration import pipeline, verdict

# Figures `register` measures (`verdict.measure`, the estimator's runner-up included), as the
# nested benchmark committed them for redkitchen (benchmarks/evaluation/six_scenes/
# 7-scenes-redkitchen.json.gz; refined errors against the ground truth in the comments).
# SC2, 3DMatch pair 1 onto 0 at 1,000 keypoints: RRE 0.4 deg, RTE 1.2 cm.
RIGHT_1000 = {"fitness": 0.818594, "icp_rotation_deg": 0.309807, "icp_shift_voxels": 0.290539,
              "inlier_ratio": 0.362745, "inlier_rmse_voxels": 0.717254, "keypoint_fitness": 0.434,
              "num_inliers": 111, "num_keypoints": 1000, "num_matches": 306, "overlap": 0.81781,
              "runner_up": True, "runner_up_deg": 17.2314, "runner_up_fitness": 0.359627,
              "runner_up_inliers": 21, "runner_up_keypoint_fitness": 0.159,
              "runner_up_support_ratio": 0.314754, "runner_up_voxels": 8.0742}
# RANSAC, 3DLoMatch pair 34 onto 0 at 250 keypoints: RRE 177 deg, RTE 229 cm.
WRONG_250 = {"fitness": 0.170732, "icp_rotation_deg": 3.09878, "icp_shift_voxels": 3.6367,
             "inlier_ratio": 0.0408163, "inlier_rmse_voxels": 1.05676, "keypoint_fitness": 0.044,
             "num_inliers": 2, "num_keypoints": 250, "num_matches": 49, "overlap": 0.127365,
             "runner_up": True, "runner_up_deg": 173.055, "runner_up_fitness": 0.145351,
             "runner_up_inliers": 2, "runner_up_keypoint_fitness": 0.044,
             "runner_up_support_ratio": 1.0, "runner_up_voxels": 46.5927}
# RANSAC, 3DLoMatch pair 50 onto 8 at 1,000 keypoints, the wrong result of highest fitness in that
# run (0.55, more than most right ones): RRE 168 deg, RTE 266 cm.
WRONG_1000_FIT = {"fitness": 0.548731, "icp_rotation_deg": 16.0989, "icp_shift_voxels": 2.23917,
                  "inlier_ratio": 0.0120482, "inlier_rmse_voxels": 1.06752,
                  "keypoint_fitness": 0.152, "num_inliers": 2, "num_keypoints": 1000,
                  "num_matches": 166, "overlap": 0.14689, "runner_up": True,
                  "runner_up_deg": 44.6955, "runner_up_fitness": 0.374177,
                  "runner_up_inliers": 3, "runner_up_keypoint_fitness": 0.142,
                  "runner_up_support_ratio": 0.93421, "runner_up_voxels": 13.2877}


def test_fit_logistic_separates_and_calibrates():
  rng = np.random.default_rng(0)
  good = rng.normal(2.0, 1.0, size=(300, 2))
  bad = rng.normal(-2.0, 1.0, size=(300, 2))
  x = np.vstack([good, bad])
  y = np.r_[np.ones(300), np.zeros(300)]
  model = verdict.fit_logistic(x, y, l2=1.0)
  z = ((x - model["mean"]) / np.asarray(model["scale"])) @ model["weights"] + model["bias"]
  p = 1 / (1 + np.exp(-z))
  assert np.mean((p > 0.5) == (y == 1)) > 0.97
  # Calibrated: where it says ~0.5..0.9, about that share is right.
  middle = (p > 0.5) & (p < 0.95)
  assert middle.sum() > 5  # two overlapping Gaussians: some judgements are uncertain
  assert 0.4 < y[middle].mean() <= 1.0


def test_thresholds_follow_the_preset():
  """15 deg and one support radius: the 3DMatch labels (30 cm) at each preset's scale, which is
  what a model of voxel-unit figures fitted on them can be about."""
  assert verdict.thresholds_for("3dmatch") == (15.0, 0.30)
  assert verdict.thresholds_for("eth") == (15.0, 0.80)
  assert verdict.thresholds_for("kitti") == (15.0, 2.0)
  assert verdict.thresholds_for("3dmatch_to_kitti") == (15.0, 3.0)


def test_outdoor_presets_say_the_model_was_not_fitted_there():
  line = verdict.judge(_figures(), "kitti").line()
  assert "RTE < 200 cm" in line and "RRE < 15 deg" in line and "not validated" in line
  assert "not validated" not in verdict.judge(_figures(), "3dmatch").line()


def test_the_committed_model_reads_this_codes_features():
  model = verdict.fitted_model()
  assert set(model["features"]) <= set(verdict.FEATURE_FUNCTIONS)
  assert len(model["weights"]) == len(model["features"]) == len(model["mean"])
  assert "fit_verdict.py" in model["fitted_on"]["script"]


def _figures(**changes):
  # A staged 3DMatch pair (hotel_uc 1 onto 0, 250 keypoints): RRE 1.2 deg, RTE 3 cm.
  figures = {"num_keypoints": 250, "num_matches": 93, "num_inliers": 13, "inlier_ratio": 0.1398,
             "keypoint_fitness": 0.152, "fitness": 0.8459, "inlier_rmse_voxels": 0.7692,
             "overlap": 0.8781, "icp_rotation_deg": 1.2685, "icp_shift_voxels": 1.6924}
  figures.update(changes)
  return figures


def test_a_clear_success_and_a_clear_failure():
  good = verdict.judge(RIGHT_1000, "3dmatch", estimator="sc2")
  bad = verdict.judge(WRONG_250, "3dmatch", estimator="ransac")
  assert good.likely_correct and good.probability > 0.8, good
  assert not bad.likely_correct and bad.probability < 0.2, bad
  assert "LIKELY WRONG" in bad.line() and "likely correct" in good.line()


def test_a_wrong_result_of_high_fitness_at_1000_keypoints_reads_likely_wrong():
  """Fitness alone would trust it; the few agreeing matches and a near-equal runner-up do not."""
  wrong = verdict.judge(WRONG_1000_FIT, "3dmatch", estimator="ransac")
  assert not wrong.likely_correct, wrong.line()
  assert verdict.judge(RIGHT_1000, "3dmatch", estimator="sc2").probability > wrong.probability


@pytest.fixture(scope="module")
def room():
  """Three overlapping synthetic fragments of one room (exact ground truth)."""
  dataset = runner.make_dataset("synthetic", seed=0)
  keys = dataset.fragments[:3]
  return dataset, keys, [dataset.load_points(k) for k in keys]


@pytest.mark.slow
def test_register_many_describes_each_cloud_once(room, weights_home, monkeypatch, tmp_path):
  del weights_home
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  calls = []
  real = api.describe  # what the pipeline calls
  monkeypatch.setattr(api, "describe", lambda *a, **k: calls.append(1) or real(*a, **k))
  _, _, clouds = room
  # RANSAC always returns its best hypothesis (right or not) on these rooms at 40 keypoints, so
  # every pair gives a result whose plumbing is checked; SC2 refuses pairs with < 3 inliers.
  results = pipeline.register_many(clouds, [(0, 1), (1, 2), (0, 2), (2, 0)],
                                   keypoints="random:40", ransac_iterations=5000,
                                   estimator="ransac", cache_dir=tmp_path / "cache")
  assert len(calls) == 3  # three clouds, four pairs
  assert [(r.source, r.target) for r in results] == [("0", "1"), ("1", "2"), ("0", "2"),
                                                     ("2", "0")]
  # Every pair gives a result (no `if`: a failure must fail the test).
  for r in results:
    assert r.registration is not None, r.error
    assert 0.0 <= r.registration.verdict.probability <= 1.0
    assert set(r.registration.timings) >= {"match", "estimate", "icp", "verdict"}
  assert results[3].registration.timings["describe_source"] == 0.0  # described for pair 3
  # A second run reads every cloud from the cache: no describing at all.
  calls.clear()
  again = pipeline.register_many(clouds, [(0, 1)], keypoints="random:40",
                                 ransac_iterations=5000, cache_dir=tmp_path / "cache")
  assert calls == [] and again[0].source == "0"
  # A sequence chains its poses into the first cloud's frame.
  chain = pipeline.register_many(clouds, sequence=True, keypoints="random:40",
                                 ransac_iterations=5000, estimator="ransac",
                                 cache_dir=tmp_path / "cache")
  assert [(r.source, r.target) for r in chain] == [("1", "0"), ("2", "1")]
  assert all(r.registration is not None for r in chain), [r.error for r in chain]
  np.testing.assert_allclose(chain[1].pose,
                             chain[0].registration.transform @ chain[1].registration.transform)


def test_register_many_refuses_unknown_names_and_no_pairs():
  clouds = {"a": np.zeros((10, 3)), "b": np.zeros((10, 3))}
  with pytest.raises(ValueError, match="not given: c"):
    pipeline.register_many(clouds, [("a", "c")])
  with pytest.raises(ValueError, match="pairs"):
    pipeline.register_many(clouds)
  with pytest.raises(ValueError, match="point_to_plane"):
    pipeline.register_many(clouds, [("a", "b")], icp="plane")


@pytest.mark.slow
def test_register_cli_many_pairs_table_and_correspondences(room, weights_home, tmp_path):
  del weights_home
  _, _, clouds = room
  for n, cloud in enumerate(clouds):
    np.save(tmp_path / f"scan{n}.npy", cloud)
  (tmp_path / "pairs.txt").write_text("# source target\nscan0.npy scan1.npy\n"
                                      "scan1.npy scan2.npy\nscan0.npy scan2.npy\n")
  result = subprocess.run(
      [sys.executable, "-m", "spinnet_jax.cli.register", "--pairs", tmp_path / "pairs.txt",
       "--keypoints", "random:40", "--table", tmp_path / "table.csv", "--icp", "point_to_plane",
       "--correspondences", tmp_path / "matches", "--estimator", "ransac"],
      capture_output=True, text=True, timeout=1800)
  assert result.returncode in (0, 3), result.stderr[-3000:]
  # Each pair's verdict line is followed by its transform (four rows of four numbers).
  lines = result.stdout.splitlines()
  starts = [n for n, line in enumerate(lines) if " -> " in line and "verdict" in line]
  assert len(starts) == 3, result.stdout
  for n in starts:
    assert all(len(lines[n + k].replace("[", " ").replace("]", " ").split()) == 4
               for k in (1, 2, 3, 4)), lines[n:n + 5]
  described = [line for line in result.stderr.splitlines() if "Described " in line]
  assert len(described) == 3, result.stderr[-3000:]  # each cloud once, for three pairs
  assert "3 pairs from 3 clouds, each described once" in result.stderr
  rows = list(csv.DictReader((tmp_path / "table.csv").open()))
  assert len(rows) == 3 and {"probability", "likely_correct", "t03", "total_s"} <= set(rows[0])
  assert len(list((tmp_path / "matches").glob("*.csv"))) == sum(
      r["status"] == "registered" for r in rows)
  trusted = sum(r.get("likely_correct") == "True" for r in rows)
  assert result.returncode == (0 if trusted == 3 else 3)


def _fake_registration(transform, probability=0.9):
  judged = verdict.Verdict(probability, probability >= 0.5, 15.0, 0.3, _figures())
  kp = np.arange(12, dtype=np.float64).reshape(4, 3)
  return pipeline.Registration(transform, 0.6, 0.01, 4, transform, 0.2, kp, kp + 1.0, judged,
                               np.array([[0, 0], [1, 1], [2, 3]]),
                               {"match": 0.1, "estimate": 0.2, "icp": 0.3, "verdict": 0.05})


def test_table_and_correspondences_in_the_files_units(tmp_path):
  from spinnet_jax.cli import register_output  # pylint: disable=g-import-not-at-top
  transform = np.eye(4)
  transform[:3, 3] = [0.5, -0.25, 1.0]  # metres, after --scale 0.001
  results = [pipeline.PairResult("a.ply", "b.ply", _fake_registration(transform)),
             pipeline.PairResult("b.ply", "c.ply", None, "RANSAC found no consensus")]
  register_output.write_table(results, tmp_path / "t.json", scale=0.001)
  rows = json.loads((tmp_path / "t.json").read_text())
  assert rows[0]["transform"][3] == pytest.approx(500.0)  # millimetres again
  assert rows[0]["probability"] == 0.9 and rows[0]["total_s"] == pytest.approx(0.65)
  assert rows[1]["status"] == "failed" and "consensus" in rows[1]["error"]
  register_output.write_table(results, tmp_path / "t.csv")
  table = list(csv.DictReader((tmp_path / "t.csv").open()))
  assert float(table[0]["t03"]) == 0.5 and table[1]["status"] == "failed"
  with pytest.raises(ValueError, match=".csv or .json"):
    register_output.write_table(results, tmp_path / "t.txt")
  path = register_output.write_correspondences(results[0].registration, tmp_path / "m.csv")
  lines = path.read_text().splitlines()
  assert lines[0] == "sx,sy,sz,tx,ty,tz,residual" and len(lines) == 4


def test_register_cli_exits_3_when_the_result_is_likely_wrong(tmp_path, monkeypatch, capsys):
  from spinnet_jax.descriptor import presets  # pylint: disable=g-import-not-at-top
  from spinnet_jax.cli import register as cli  # pylint: disable=g-import-not-at-top
  cloud = np.random.default_rng(0).uniform(0, 2, size=(500, 3))
  for name in ("a.npy", "b.npy"):
    np.save(tmp_path / name, cloud)

  class Loaded:
    preset = presets.get_preset("3dmatch")

  monkeypatch.setattr(cli, "_load_model", lambda args: Loaded())
  # The command's process-wide log and filter set-up is not for the test process.
  monkeypatch.setattr(cli, "plain_log_lines", lambda verbose: None)
  monkeypatch.setattr(cli, "quiet_startup_noise", lambda: None)
  for probability, status in ((0.2, 3), (0.9, 0)):
    fake = _fake_registration(np.eye(4))
    fake = pipeline.Registration(**{**fake.__dict__, "verdict": verdict.Verdict(
        probability, probability >= 0.5, 15.0, 0.3, _figures())})
    monkeypatch.setattr(pipeline, "register", lambda *a, fake=fake, **k: fake)
    assert cli.main([str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--table",
                     str(tmp_path / "t.json")]) == status
    out = capsys.readouterr()
    assert ("LIKELY WRONG" in out.out) == (status == 3)
    assert ("exit status 3" in out.err) == (status == 3)
  assert json.loads((tmp_path / "t.json").read_text())[0]["probability"] == 0.9


def test_a_cloud_draws_the_same_keypoints_alone_and_in_a_list(monkeypatch):
  """Keypoints depend on the seed and the cloud, not on the cloud's place in a list."""
  from helpers import (  # pylint: disable=g-import-not-at-top
      random_model, small_preset, surface_cloud)
  rng = np.random.default_rng(0)
  clouds = [surface_cloud(rng, 1500, 1.0) for _ in range(3)]
  seen = []
  monkeypatch.setattr(pipeline, "_align", lambda s, t, **k: seen.append(
      (s.keypoints, t.keypoints)) or (_ for _ in ()).throw(pipeline.RegistrationError("x")))
  model = random_model(small_preset(points_per_patch=64))
  with pytest.raises(pipeline.RegistrationError):
    pipeline.register(clouds[2], clouds[1], model=model, keypoints="random:8")
  alone = seen.pop()
  pipeline.register_many(clouds, [(0, 1), (2, 1)], model=model, keypoints="random:8")
  in_list = seen.pop()  # pair (2, 1), clouds 2 and 1 at list positions 2 and 1
  np.testing.assert_array_equal(alone[0], in_list[0])
  np.testing.assert_array_equal(alone[1], in_list[1])
  assert not np.array_equal(alone[0], alone[1])  # two clouds draw independently
  assert pipeline.cloud_seed(0, clouds[0]) != pipeline.cloud_seed(1, clouds[0])


def test_printing_a_registration_is_a_few_lines():
  text = repr(_fake_registration(np.eye(4)))
  assert len(text.splitlines()) == 1 and len(text) < 400, text
  assert "probability=0.90" in text and "num_matches=4" in text


def test_register_cli_refuses_target_sensor_with_pairs(tmp_path, capsys):
  from spinnet_jax.cli import register as cli  # pylint: disable=g-import-not-at-top
  (tmp_path / "pairs.txt").write_text("a.npy b.npy\n")
  with pytest.raises(SystemExit) as stop:
    cli.main(["--pairs", str(tmp_path / "pairs.txt"), "--target_sensor", "0,0,1"])
  assert stop.value.code == 2
  assert "--target_sensor is for one pair" in capsys.readouterr().err


def test_register_reads_spinnet_describe_output(tmp_path, monkeypatch):
  """descriptors=(file, file): the stored keypoints and descriptors, nothing described."""
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from helpers import (  # pylint: disable=g-import-not-at-top
      random_model, small_preset, surface_cloud)
  rng = np.random.default_rng(1)
  model = random_model(small_preset(points_per_patch=64))
  for name in ("a", "b"):
    np.save(tmp_path / f"{name}.npy", surface_cloud(rng, 1500, 1.0))
  spinnet_jax.describe_files([str(tmp_path / "*.npy")], tmp_path / "desc", keypoints="random:9",
                             model=model)
  seen = []
  aligned = _fake_registration(np.eye(4))
  monkeypatch.setattr(pipeline, "_align", lambda s, t, **k: seen.append((s, t)) or aligned)
  monkeypatch.setattr(api, "describe", lambda *a, **k: pytest.fail("described again"))
  clouds = [np.load(tmp_path / f"{n}.npy") for n in ("a", "b")]
  files = (tmp_path / "desc" / "a.npz", tmp_path / "desc" / "b.npz")
  assert pipeline.register(*clouds, model=model, descriptors=files) is aligned
  from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
  stored = describe_many.read_descriptors(files[0])
  np.testing.assert_array_equal(seen[0][0].keypoints, stored["keypoints"])
  np.testing.assert_array_equal(seen[0][0].descriptors, stored["descriptors"])
  other = random_model(small_preset(points_per_patch=64, name="other_small"), seed=1)
  with pytest.raises(ValueError, match="describe again with this model"):
    pipeline.register(*clouds, model=other, descriptors=files)
  with pytest.raises(FileNotFoundError, match="spinnet-describe"):
    pipeline.register(*clouds, model=model, descriptors=(tmp_path / "x.npz", files[1]))


def test_describing_first_registers_as_registering_directly(tmp_path, monkeypatch):
  """spinnet-describe's files and register's own describing draw each cloud with the same seed:
  the same keypoints and descriptors reach the estimator; a smaller count reads the files'
  first rows, and a larger one asks for describing the difference. (The transform itself, from a
  real model: tests/cli/test_entry_points.py.)"""
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from helpers import (  # pylint: disable=g-import-not-at-top
      random_model, small_preset, surface_cloud)
  rng = np.random.default_rng(2)
  model = random_model(small_preset(points_per_patch=64))
  base = surface_cloud(rng, 1500, 1.0)
  clouds = [base, base[rng.permutation(len(base))[:1200]] + [0.05, 0.0, 0.0]]
  for name, cloud in zip("ab", clouds):
    np.save(tmp_path / f"{name}.npy", cloud)
  spinnet_jax.describe_files([str(tmp_path / "*.npy")], tmp_path / "desc", keypoints="random:40",
                             model=model, seed=3)
  files = (tmp_path / "desc" / "a.npz", tmp_path / "desc" / "b.npz")
  seen = []
  monkeypatch.setattr(pipeline, "_align", lambda s, t, **k: seen.append((s, t)) or
                      _fake_registration(np.eye(4)))
  for keypoints in ("random:40", "random:25"):
    pipeline.register(*clouds, model=model, keypoints=keypoints, seed=3)
    pipeline.register(*clouds, model=model, keypoints=keypoints, seed=3, descriptors=files)
    (direct, stored) = seen[-2:]
    for a, b in zip(direct, stored):
      assert len(a.keypoints) == int(keypoints.split(":")[1])
      np.testing.assert_array_equal(a.keypoints, b.keypoints)
      np.testing.assert_allclose(a.descriptors, b.descriptors, rtol=0, atol=1e-6)
  with pytest.raises(ValueError, match="describes only the 20 new ones"):
    pipeline.register(*clouds, model=model, keypoints="random:60", seed=3, descriptors=files)
  with pytest.raises(ValueError, match="drawn with seed 3"):
    pipeline.register(*clouds, model=model, keypoints="random:25", seed=4, descriptors=files)


def test_adaptive_keypoints_double_until_likely_correct_and_describe_no_patch_twice(
    tmp_path, monkeypatch):
  """adaptive:START:CAP: rounds of START, 2 START, ... keypoints a cloud, each describing only the
  new ones, stopping at the first likely-correct verdict; every round of a pair hands the
  estimator the same keypoints, descriptors and seed alone, in register_many beside another pair
  and through spinnet-register --pairs, so the same result on each route."""
  from helpers import (  # pylint: disable=g-import-not-at-top
      random_model, small_preset, surface_cloud)
  from spinnet_jax.cli import register as register_cli  # pylint: disable=g-import-not-at-top
  from spinnet_jax.cli import register_pairs  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(4)
  model = random_model(small_preset(points_per_patch=64))
  names = [tmp_path / f"scan{n}.npy" for n in range(3)]
  for name in names:
    np.save(name, surface_cloud(rng, 1500, 1.0))
  clouds = [np.load(name) for name in names]
  described_rows = []
  real = api.describe
  monkeypatch.setattr(api, "describe", lambda p, k, **kw: described_rows.append(len(k)) or
                      real(p, k, **kw))
  counts, inputs = [], []

  def fake_align(s, t, **k):
    counts.append(len(s.keypoints))
    inputs.append((s.keypoints.copy(), s.descriptors.copy(), t.keypoints.copy(),
                   t.descriptors.copy(), k.get("seed"), k.get("estimator")))
    # Likely correct from 20 keypoints a cloud on, sure enough to stop (above the default stop)
    # from 40.
    probability = 0.995 if len(s.keypoints) >= 40 else 0.6 if len(s.keypoints) >= 20 else 0.1
    return _fake_registration(np.eye(4), probability=probability)

  def same_rounds(route, want):
    assert len(route) == len(want)
    for got, expected in zip(route, want):
      for x, y in zip(got[:4], expected[:4]):
        np.testing.assert_array_equal(x, y)
      assert got[4:] == expected[4:]

  monkeypatch.setattr(pipeline, "_align", fake_align)
  alone = pipeline.register(clouds[0], clouds[1], model=model, keypoints="adaptive:10:80")
  assert counts == [10, 20, 40] and alone.keypoint_rounds == (10, 20, 40)
  assert alone.patches_described == 80
  # 10 + 10 + 20 new patches a cloud: none twice.
  assert sorted(described_rows) == [10, 10, 10, 10, 20, 20]
  assert "rounds=[10, 20, 40]" in repr(alone)
  alone_inputs = list(inputs)
  counts.clear()
  inputs.clear()
  many = pipeline.register_many(clouds, [(2, 1), (0, 1)], model=model, keypoints="adaptive:10:80")
  assert [r.registration.keypoint_rounds for r in many] == [(10, 20, 40), (10, 20, 40)]
  assert many[1].registration.patches_described == alone.patches_described
  same_rounds(inputs[3:], alone_inputs)  # the second pair's rounds
  inputs.clear()
  (tmp_path / "pairs.txt").write_text(f"{names[2]} {names[1]}\n{names[0]} {names[1]}\n")
  args = register_cli._parser().parse_args(  # pylint: disable=protected-access
      ["--pairs", str(tmp_path / "pairs.txt"), "--keypoints", "adaptive:10:80"])
  assert register_pairs.run(args, "adaptive:10:80", None, args.icp, lambda a: model,
                            lambda *a, **k: None,
                            register_cli._stored) == 0  # pylint: disable=protected-access
  same_rounds(inputs[3:], alone_inputs)
  # A stop of 0.5 ends at the first likely-correct round.
  counts.clear()
  early = pipeline.register(clouds[0], clouds[1], model=model, keypoints="adaptive:10:80:0.5")
  assert counts == [10, 20] and early.keypoint_rounds == (10, 20)
  # Never likely correct: every round up to the cap, the last one returned.
  monkeypatch.setattr(pipeline, "_align", lambda s, t, **k: _fake_registration(
      np.eye(4), probability=0.1))
  capped = pipeline.register(clouds[0], clouds[1], model=model, keypoints="adaptive:10:50")
  assert capped.keypoint_rounds == (10, 20, 40, 50) and capped.patches_described == 100
  for bad in ("adaptive:300:200", "adaptive:10:80:1.5", "adaptive:10:80:0.5:1"):
    with pytest.raises(ValueError, match="adaptive:START:CAP"):
      pipeline.register(clouds[0], clouds[1], model=model, keypoints=bad)
