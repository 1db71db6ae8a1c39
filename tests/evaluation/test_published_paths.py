"""The published protocol through the real data-set wrappers: pair direction, KITTI ICP ground
truth, and the two crashes of issue 17 (keypoint specs and templates under `published`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from spinnet_jax.evaluation import protocols, runner
from spinnet_jax.registration import ground_truth, metrics
from spinnet_jax import keypoints
from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset, ResampledDataset


def _onehot_backend():
  def describe(points, keypoints_, seed):
    del points, seed  # row i of every fragment gets the same code: rows are the true matches
    return np.eye(len(keypoints_), 64)
  return runner.DescriptorBackend(identity="one-hot", describe=describe, name="onehot")


@pytest.fixture(scope="module")
def small_lidar():
  from spinnet_jax.datasets import synthetic_lidar  # pylint: disable=g-import-not-at-top
  return synthetic_lidar.SyntheticLidar(synthetic_lidar.SyntheticLidarConfig(
      num_scenes=1, scans_per_scene=2, azimuth_steps=600), seed=3)


def test_published_synthetic_lidar_with_random_keypoints_runs(small_lidar, tmp_path):
  """`evaluate.py --dataset synthetic_lidar --protocol published --keypoints random:20` raised a
  TypeError: ResampledDataset.keypoints took no `replace`."""
  spec = keypoints.parse_spec("random:20")
  dataset = ResampledDataset(small_lidar, spec)
  protocol = protocols.make_protocol("published", dataset, num_keypoints=spec.count)
  key = dataset.fragments[0]
  drawn = dataset.keypoints(key, dataset.load_points(key), 20, replace=True)
  assert drawn.shape == (20, 3)  # the KITTI script's draw: with replacement, the spec's count
  backend = runner.fpfh_backend(2.0)
  result = runner.evaluate(dataset, backend, protocol, cache_dir=tmp_path)
  assert len(result["pairs"]) == 1 and "rte" in result["pairs"][0]
  assert "1 computed" in result["protocol"]["ground_truth"]
  row = result["pairs"][0]
  assert row["icp_shift_m"] < 0.2 and "rte_given" in row  # the exact synthetic truth, unrefined
  again = runner.evaluate(dataset, backend, protocol, cache_dir=tmp_path)
  assert "1 from the cache" in again["protocol"]["ground_truth"]
  assert again["pairs"][0]["estimated_transform"] == result["pairs"][0]["estimated_transform"]


def test_script_icp_composes_as_the_kitti_script(small_lidar):
  """M2 = M @ T_icp: ICP of the M-moved first scan onto the second, from the identity."""
  pair = small_lidar.pairs[0]
  source = small_lidar.load_points(pair.source_key)[::4]
  target = small_lidar.load_points(pair.target_key)[::4]
  off = np.eye(4)
  off[:3, 3] = (0.04, -0.03, 0.0)  # a pose-derived transform a few centimetres off the truth
  start = off @ pair.transform
  refined = ground_truth.script_icp(source, target, start)
  assert metrics.translation_error(refined, pair.transform) < \
      metrics.translation_error(start, pair.transform)
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top
  icp = alignment.refine_with_icp(metrics.transform_points(start, source), target, np.eye(4),
                                  distance_threshold=0.10, max_iterations=400)
  np.testing.assert_allclose(refined, start @ icp.transform, atol=1e-9)


def test_refined_pairs_from_the_data_set_are_kept():
  pair = FragmentPair("00", "a", "b", np.eye(4), refined=True)

  class _Given(RegistrationDataset):
    def load_points(self, key):
      raise AssertionError("a refined pair needs no ICP")

  pairs, source = ground_truth.refine_pairs(_Given([pair]), None)
  assert pairs == [pair] and "1 given by the data set" in source


@pytest.fixture(scope="module")
def small_rooms():
  from spinnet_jax.datasets import synthetic  # pylint: disable=g-import-not-at-top
  return synthetic.SyntheticIndoor(synthetic.SyntheticConfig(num_scenes=1, image_size=(160, 120)),
                                   seed=5)


def _write_keypoint_files(dataset, root, count=30):
  for scene, fragment in dataset.fragments:
    points = dataset.load_points((scene, fragment))
    rows = np.random.default_rng(len(points)).choice(len(points), count, replace=False)
    path = root / scene / f"{fragment}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt="%d")
  return str(root / "{scene}" / "{fragment}.txt")


def test_keypoint_template_without_num_keypoints_uses_every_file_keypoint(small_rooms, tmp_path):
  """`--keypoints 'kp/{scene}/{fragment}.txt'` without `--num_keypoints` failed in Protocol."""
  import evaluate  # pylint: disable=g-import-not-at-top  (the entry point's own flag handling)
  template = _write_keypoint_files(small_rooms, tmp_path)
  evaluate.FLAGS(["evaluate.py", "--dataset", "synthetic", "--keypoints", template])
  try:
    dataset, count = evaluate._keypoints(small_rooms)  # pylint: disable=protected-access
  finally:
    evaluate.FLAGS.unparse_flags()
  assert count is None and dataset.has_keypoint_file(dataset.fragments[0])
  dataset.pairs = dataset.pairs[:1]
  for name in protocols.PROTOCOLS:
    protocol = dataclasses.replace(protocols.make_protocol(name, dataset, num_keypoints=count),
                                   register=False)
    assert "every keypoint of each file" in "\n".join(protocol.lines(dataset, _onehot_backend()))
    result = runner.evaluate(dataset, _onehot_backend(), protocol)
    assert result["pairs"][0]["num_matches"] == 30  # all 30 rows of each file
  subset = dataset.keypoints(dataset.fragments[0], dataset.load_points(dataset.fragments[0]), 10)
  assert subset.shape == (10, 3)  # a count below the file's takes a seeded subset


class _Asymmetric(RegistrationDataset):
  """One 3DMatch-like pair: gt.log's i = "cloud_bin_0" (the pair's target), j = "cloud_bin_1"."""

  name = "asymmetric"

  def __init__(self):
    rng = np.random.default_rng(0)
    self.clouds = {("s", "cloud_bin_0"): rng.uniform(-1, 1, (40, 3))}
    truth = np.eye(4)
    truth[:3, 3] = (0.5, 0.0, 0.0)  # x_i = M x_j
    self.clouds[("s", "cloud_bin_1")] = metrics.transform_points(np.linalg.inv(truth),
                                                                 self.clouds[("s", "cloud_bin_0")])
    super().__init__([FragmentPair("s", "cloud_bin_1", "cloud_bin_0", truth,
                                   information=np.eye(6), registration_eligible=True)])

  def load_points(self, key):
    return self.clouds[key]

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    return points


def test_published_registers_gt_log_i_onto_j_and_scores_in_the_pair_direction():
  dataset = _Asymmetric()
  published = protocols.make_protocol("published", dataset, num_keypoints=40)
  row = runner.evaluate(dataset, _onehot_backend(), published)["pairs"][0]
  assert row["ransac_source"] == "cloud_bin_0"  # the script's cloud_bin_s, i of "i j"
  assert row["registered"] and row["rte"] < 1e-5 and row["inlier_ratio"] == 1.0
  # Stored in the pair's direction (x_i = T x_j), comparable with gt.log's M.
  np.testing.assert_allclose(np.reshape(row["estimated_transform"], (4, 4)),
                             dataset.pairs[0].transform, atol=1e-5)
  default = protocols.make_protocol("default", dataset, num_keypoints=40)
  row = runner.evaluate(dataset, _onehot_backend(), default)["pairs"][0]
  assert row["ransac_source"] == "cloud_bin_1" and row["registered"]
