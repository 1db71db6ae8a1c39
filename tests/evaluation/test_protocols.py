"""The published protocol, rule by rule on hand-made pairs (issue 8), and
feature-matching RANSAC."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spinnet_jax.evaluation import protocols, report, runner
from spinnet_jax.registration import alignment, metrics, ransac
from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset
from helpers import REPO_ROOT


def _rigid(yaw: float, translation) -> np.ndarray:
  c, s = np.cos(yaw), np.sin(yaw)
  out = np.eye(4)
  out[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
  out[:3, 3] = translation
  return out


class _Named(RegistrationDataset):
  def __init__(self, name, criterion):
    self.name, self.success_criterion = name, criterion
    super().__init__([])


def test_published_rules_per_data_set():
  threedmatch = protocols.make_protocol("published", _Named("3dmatch", "rmse"))
  assert (threedmatch.ransac_matches, threedmatch.ransac_n, threedmatch.ransac_checkers,
          threedmatch.ransac_iterations, threedmatch.ransac_validations,
          threedmatch.ransac_confidence, threedmatch.ransac_distance,
          threedmatch.ransac_scoring) == ("mutual", 3, False, 50_000, 1000, 1.0, 0.05,
                                          "correspondences")
  assert threedmatch.ransac_rules() == ransac.PUBLISHED_CORRESPONDENCE
  assert threedmatch.ir_pairs == "matched" and threedmatch.shared_subsets
  assert threedmatch.swap_pairs and threedmatch.script_means
  kitti = protocols.make_protocol("published", _Named("kitti", "rte_rre"))
  assert (kitti.ransac_matches, kitti.ransac_n, kitti.ransac_checkers, kitti.ransac_iterations,
          kitti.ransac_validations, kitti.ransac_confidence, kitti.ransac_distance) == (
              "features", 4, True, 50_000, 1000, 1.0, 0.3)
  assert kitti.ransac_rules() == ransac.PUBLISHED_FEATURES
  assert kitti.kitti_errors == "per_criterion" and kitti.keypoints_with_replacement
  assert kitti.refine_ground_truth and not kitti.swap_pairs  # the script's source is t0
  eth = protocols.make_protocol("published", _Named("eth", "none"))
  assert (eth.ransac_matches, eth.ransac_n, eth.ransac_distance) == ("features", 3, 0.05)
  assert eth.ransac_validations == 1000 and eth.swap_pairs
  default = protocols.make_protocol("default", _Named("kitti", "rte_rre"),
                                    dataclasses.make_dataclass("P", ["support_radius"])(2.0))
  assert (default.ransac_matches, default.ir_pairs, default.kitti_errors) == (
      "mutual", "all", "successful")
  assert default.ransac_rules() == dataclasses.replace(ransac.CURRENT)
  assert not (default.swap_pairs or default.refine_ground_truth or default.script_means)
  assert default.ransac_distance == pytest.approx(2.0 / 6)
  assert protocols.make_protocol("published", _Named("kitti", "rte_rre"),
                                 ransac_iterations=7).ransac_iterations == 7
  with pytest.raises(ValueError, match="Unknown protocol"):
    protocols.make_protocol("paper", _Named("kitti", "rte_rre"))
  with pytest.raises(ValueError, match="ir_pairs"):
    protocols.Protocol(ir_pairs="some")
  with pytest.raises(ValueError, match="num_keypoints"):
    protocols.Protocol(num_keypoints=0)
  assert protocols.Protocol(num_keypoints=None).num_keypoints is None  # every file keypoint
  for topic in ("inlier ratio", "RANSAC", "KITTI errors", "KITTI keypoints", "pair direction",
                "KITTI ground truth"):
    assert topic in protocols.DEFAULT_DIFFERENCES_HELP
  for topic in ("RANSAC sampling", "keypoints", "descriptors", "3dmatch_rotated"):
    assert topic in protocols.DIFFERENCES_HELP


def test_no_claim_of_exactness_where_differences_remain():
  """README, --help and the protocol docstrings may say "exactly" of `published` only if
  DIFFERENCES were empty."""
  assert protocols.DIFFERENCES  # so no text may claim it
  root = REPO_ROOT
  for path in ("README.md", "evaluate.py", "spinnet_jax/evaluation/protocols.py",
               "spinnet_jax/evaluation/runner.py", "spinnet_jax/registration/ransac.py"):
    text = (root / path).read_text()
    for sentence in text.replace("\n", " ").split(". "):
      if "published" in sentence and "exactly" in sentence:
        raise AssertionError(f"{path} says 'exactly' of the published protocol: {sentence!r}")


def test_inlier_ratio_published_averages_the_matched_pairs_only():
  ratios = [7 / 8, 1.0, 0.0]
  assert metrics.mean_inlier_ratio(ratios, 0.9, "all") == pytest.approx(15 / 24)
  assert metrics.mean_inlier_ratio(ratios, 0.9, "matched") == 1.0
  assert np.isnan(metrics.mean_inlier_ratio([0.0, 0.01], 0.05, "matched"))


def test_kitti_errors_published_average_each_criterion_on_its_own():
  errors = metrics.kitti_mean_errors([0.1, 3.0, 0.5], [6.0, 1.0, 2.0])
  assert errors["RTE_cm"] == pytest.approx(30.0)  # pairs 1 and 3: RTE < 2 m
  assert errors["RRE_deg"] == pytest.approx(1.5)  # pairs 2 and 3: RRE < 5 deg
  assert metrics.success_rate([0.1, 3.0, 0.5], [6.0, 1.0, 2.0]) == pytest.approx(1 / 3)


def test_feature_matching_ransac_recovers_the_transform_from_nearest_descriptors():
  rng = np.random.default_rng(0)
  source = rng.uniform(-10, 10, size=(60, 3))
  truth = _rigid(0.4, (5.0, -2.0, 0.3))
  target = metrics.transform_points(truth, source)
  descriptors = rng.normal(size=(60, 16))
  # 20 source keypoints get the descriptor of a wrong target point: outliers RANSAC must reject.
  wrong = descriptors.copy()
  wrong[:20] = descriptors[rng.permutation(60)[:20]] + 1e-3
  result = alignment.ransac_on_features(source, target, wrong, descriptors,
                                        distance_threshold=0.3, max_iterations=5000)
  np.testing.assert_allclose(result.transform, truth, atol=1e-6)
  assert result.num_matches == 60
  with pytest.raises(ValueError, match="rows of their keypoints"):
    alignment.ransac_on_features(source, target, descriptors[:5], descriptors,
                                 distance_threshold=0.3)


class _KittiLike(RegistrationDataset):
  """Two scans per pair whose every point is a keypoint with a one-hot identity descriptor."""

  name = "kitti_like"
  success_criterion = "rte_rre"

  def __init__(self):
    rng = np.random.default_rng(1)
    self.clouds, self.calls = {}, []
    pairs = []
    for scene, truth in (("00", _rigid(0.2, (10.5, 0.0, 0.0))), ("01", _rigid(-0.1, (0, 11, 0)))):
      source = rng.uniform(-15, 15, size=(40, 3))
      self.clouds[(scene, "a")] = source
      self.clouds[(scene, "b")] = metrics.transform_points(truth, source)
      pairs.append(FragmentPair(scene, "a", "b", truth))
    super().__init__(pairs)

  def load_points(self, key):
    return self.clouds[key]

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    self.calls.append(replace)
    return points


def _identity_backend():
  def describe(points, keypoints, seed):
    del points, seed
    return np.eye(len(keypoints), 64)
  return runner.DescriptorBackend(identity="one-hot", describe=describe, name="onehot")


def test_published_kitti_protocol_end_to_end_on_hand_scans():
  dataset = _KittiLike()
  protocol = protocols.make_protocol("published", dataset, num_keypoints=40)
  results = runner.evaluate(dataset, _identity_backend(), protocol)
  assert dataset.calls == [True] * 4  # keypoints drawn with replacement, as the script does
  assert all(row["registered"] for row in results["pairs"])
  assert results["overall"]["RR"] == 1.0 and results["overall"]["RTE_cm"] < 1e-4
  assert results["protocol"]["name"] == "published"
  assert results["protocol"]["ransac_matches"] == "features"
  lines = "\n".join(protocol.lines(dataset, _identity_backend()))
  assert "Protocol 'published'" in lines and "with replacement" in lines


class _WithKeypointFiles(RegistrationDataset):
  """A 3DMatch-like pair with 'keypoint files' of 6 rows whose row i corresponds in both."""

  name = "files"

  def __init__(self):
    self.clouds = {("s", "a"): np.arange(18.0).reshape(6, 3)}
    self.clouds[("s", "b")] = self.clouds[("s", "a")] + (1.0, 0, 0)
    super().__init__([FragmentPair("s", "a", "b", _rigid(0.0, (1.0, 0, 0)),
                                   information=np.eye(6) * 10)])

  def load_points(self, key):
    return self.clouds[key]

  def keypoints(self, key, points, num_keypoints):
    return points[:num_keypoints]

  def has_keypoint_file(self, key):
    return True


def test_published_keypoint_subsets_share_one_index_set_per_pair():
  dataset = _WithKeypointFiles()
  protocol = protocols.Protocol(name="published", num_keypoints=4, shared_subsets=True,
                                register=False)
  row = runner.evaluate(dataset, _identity_backend(), protocol)["pairs"][0]
  # Same rows on both sides: every one of the 4 subset keypoints matches its counterpart.
  assert row["num_matches"] == 4 and row["inlier_ratio"] == 1.0
  per_fragment = dataclasses.replace(protocol, shared_subsets=False)
  row = runner.evaluate(dataset, _identity_backend(), per_fragment)["pairs"][0]
  assert row["num_matches"] == 4  # the first 4 rows of each "file"


def test_published_ir_of_a_scene_without_matched_pairs_is_nan_as_the_script_prints_it():
  rows = [dict(inlier_ratio=r, matched=False, num_matches=10, num_inliers=0) for r in (0.0, 0.01)]
  residuals = [np.full(10, 1.0), np.full(10, 1.0)]
  published = protocols.make_protocol("published", _Named("3dmatch", "rmse"))
  summary = runner._summary(rows, residuals, published)  # pylint: disable=protected-access
  assert np.isnan(summary["IR"]) and summary["FMR"] == 0.0
  default = runner._summary(rows, residuals,  # pylint: disable=protected-access
                            protocols.make_protocol("default", _Named("3dmatch", "rmse")))
  assert default["IR"] == pytest.approx(0.005)


class _TwoScenes(RegistrationDataset):
  """Scene "good" matches every keypoint; scene "bad" none (its target is shuffled)."""

  name = "two_scenes"

  def __init__(self):
    rng = np.random.default_rng(3)
    self.clouds = {}
    pairs = []
    for scene in ("bad", "good"):
      source = rng.uniform(-1, 1, size=(12, 3))
      self.clouds[(scene, "a")] = source
      self.clouds[(scene, "b")] = source[::-1] if scene == "bad" else source.copy()
      pairs.append(FragmentPair(scene, "a", "b", np.eye(4), information=np.eye(6)))
    super().__init__(pairs)

  def load_points(self, key):
    return self.clouds[key]

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    return points


def test_published_json_mean_ir_is_nan_when_a_scene_has_no_matched_pair():
  dataset = _TwoScenes()
  published = dataclasses.replace(
      protocols.make_protocol("published", _Named("3dmatch", "rmse"), num_keypoints=12),
      register=False, shared_subsets=False)
  result = runner.evaluate(dataset, _identity_backend(), published)
  assert np.isnan(result["scenes"]["bad"]["IR"]) and result["scenes"]["good"]["IR"] == 1.0
  assert np.isnan(result["mean"]["IR"])  # sum / count over the scenes, as the script divides
  assert result["mean_of_scenes_with_a_value"]["IR"] == 1.0
  table = report.format_table(result)
  assert "IR mean nan, as the script prints it" in table and "100.0 %" in table
  dataset.pairs = dataset.pairs[:1]  # the "bad" scene alone: no scene has an IR to average
  alone = runner.evaluate(dataset, _identity_backend(), published)
  assert np.isnan(alone["mean"]["IR"]) and "no scene has a pair" in report.format_table(alone)
  dataset = _TwoScenes()
  default = dataclasses.replace(published, name="default", ir_pairs="all", script_means=False)
  result = runner.evaluate(dataset, _identity_backend(), default)
  assert result["mean"]["IR"] == pytest.approx(0.5 * (1.0 + result["scenes"]["bad"]["IR"]))
