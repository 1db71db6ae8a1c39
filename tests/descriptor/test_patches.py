"""Patch building (docs/model.md section 1): index-order and random sampling, keypoint rows."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from helpers import small_preset, surface_cloud
from spinnet_jax.descriptor import patches


def _brute_force_index_order(points, keypoint, radius, n):
  d = (points.astype(np.float32) - keypoint.astype(np.float32))
  sq = d * d
  d2 = (sq[:, 0] + sq[:, 1]) + sq[:, 2]
  hits = np.flatnonzero(d2 < np.float32(radius) * np.float32(radius))[:n]
  rows = np.full(n, -1)
  rows[:min(hits.size, n - 1)] = hits[:n - 1]
  return rows, int((d2 < np.float32(radius) * np.float32(radius)).sum())


def test_index_order_takes_first_hits_in_the_seeded_scan_order():
  preset = small_preset("kitti", points_per_patch=128)
  rng = np.random.default_rng(0)
  cloud = rng.uniform(-3, 3, size=(5000, 3)).astype(np.float32)
  keypoints = cloud[[0, 17, 4000]]
  rows, counts = patches.neighbour_indices(cloud, keypoints, preset, seed=5)
  order = np.asarray(patches.scan_order(len(cloud), preset, jax.random.key(5)))
  np.testing.assert_array_equal(np.sort(order), np.arange(len(cloud)))
  for i, keypoint in enumerate(keypoints):
    expected, count = _brute_force_index_order(cloud[order], keypoint, preset.support_radius, 128)
    np.testing.assert_array_equal(np.asarray(rows[i]), np.where(expected < 0, -1, order[expected]))
    assert int(counts[i]) == count
  again, _ = patches.neighbour_indices(cloud, keypoints, preset, seed=5)
  np.testing.assert_array_equal(np.asarray(again), np.asarray(rows))


def test_cloud_in_sweep_order_gives_patches_covering_the_ball_not_a_wedge():
  """A Velodyne file lists points by azimuth; the first n hits in file order are one wedge."""
  preset = small_preset("kitti", points_per_patch=256)
  rng = np.random.default_rng(3)
  ground = np.concatenate([rng.uniform(-12, 12, size=(40000, 2)), np.full((40000, 1), -1.7)], 1)
  sweep = ground[np.argsort(np.arctan2(ground[:, 1], ground[:, 0]))]  # stored in sweep order
  keypoint = np.array([[10.0, 0.0, -1.7]])
  rows, counts = patches.neighbour_indices(sweep, keypoint, preset, seed=0)
  assert int(counts[0]) > 600  # dense: the patch is a 255-subset of the ball
  body = sweep[np.asarray(rows)[0, :-1]] - keypoint
  # Shuffled first: both sides of the keypoint's azimuth, out to the ball's edge.
  assert 0.35 < np.mean(body[:, 1] > 0) < 0.65
  assert body[:, 1].min() < -1.5 and body[:, 1].max() > 1.5
  wedge = sweep[np.flatnonzero(np.linalg.norm(sweep - keypoint, axis=1) < 2.0)[:255]] - keypoint
  assert np.mean(wedge[:, 1] > 0) < 0.05, "the fixture must be in sweep order"


def test_random_sampling_dense_patch_is_a_distinct_subset():
  preset = small_preset("3dmatch", points_per_patch=256)
  rng = np.random.default_rng(1)
  cloud = surface_cloud(rng, 4000, 0.3)
  keypoints = cloud[:4]
  rows, counts = patches.neighbour_indices(cloud, keypoints, preset, seed=3)
  rows = np.asarray(rows)
  assert (np.asarray(counts) > 256).all()
  for i in range(4):
    body = rows[i, :-1]
    assert rows[i, -1] == patches.KEYPOINT_ROW
    assert np.unique(body).size == 255, "rows must be distinct neighbours"
    assert (np.linalg.norm(cloud[body] - keypoints[i], axis=1) < 0.3).all()
  again, _ = patches.neighbour_indices(cloud, keypoints, preset, seed=3)
  np.testing.assert_array_equal(np.asarray(again), rows)
  other, _ = patches.neighbour_indices(cloud, keypoints, preset, seed=4)
  assert not np.array_equal(np.asarray(other), rows), "the seed must change the draw"


@pytest.mark.parametrize("m", [1, 7, 100, 200])
def test_random_sampling_sparse_patch_repeats_every_neighbour(m):
  """m < n neighbours: each repeated ceil((n - m) / m) times, the rest drawn once more."""
  n = 256
  preset = small_preset("3dmatch", points_per_patch=n)
  rng = np.random.default_rng(m)
  near = rng.uniform(-0.1, 0.1, size=(m, 3))
  far = rng.uniform(5, 6, size=(300, 3))
  cloud = np.concatenate([far[:150], near, far[150:]])
  keypoint = near[:1]
  rows, counts = patches.neighbour_indices(cloud, keypoint, preset, seed=0)
  rows = np.asarray(rows)[0]
  assert int(counts[0]) == m
  t = -(-(n - m) // m)
  body = rows[:-1]
  uses = np.bincount(body[body >= 0] - 150, minlength=m)
  # Rows 0..m*t-1 hold t full copies; rows m*t..n-1 one more neighbour each, the last row is
  # then overwritten by the keypoint.
  assert uses.sum() == n - 1
  assert set(np.unique(uses)) <= {t, t + 1}
  assert (uses == t + 1).sum() == n - 1 - m * t


def test_no_neighbour_gives_a_keypoint_only_patch():
  preset = small_preset("3dmatch", points_per_patch=64)
  cloud = np.array([[10.0, 0, 0], [11.0, 0, 0]])
  offsets, counts = patches.extract_patches(cloud, np.zeros((1, 3)), preset)
  assert int(counts[0]) == 0
  np.testing.assert_array_equal(np.asarray(offsets), 0.0)


def test_extract_patches_is_jittable_and_centres_on_the_keypoint():
  preset = small_preset("3dmatch", points_per_patch=128)
  cloud = surface_cloud(np.random.default_rng(2), 2000, 0.3).astype(np.float32)
  fn = jax.jit(lambda p, k, key: patches.extract_patches(p, k, preset, key=key))
  offsets, _ = fn(cloud, cloud[:3], jax.random.key(0))
  offsets = np.asarray(offsets)
  assert offsets.shape == (3, 128, 3)
  np.testing.assert_array_equal(offsets[:, -1], 0.0)
  assert (np.linalg.norm(offsets, axis=-1) < 0.3).all()


def test_scan_order_needs_a_key():
  with pytest.raises(ValueError, match="PRNG key"):
    patches.scan_order(10, small_preset("kitti"), None)


@pytest.mark.slow
def test_golden_kitti_scan_agrees_with_the_published_descriptors(shared_dir, weights_home, golden):
  """The real Velodyne scan (sweep order) at the golden keypoints, `kitti` preset (issue 8)."""
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  g = golden("kitti")
  dense = g["num_neighbors"] >= 2048
  keypoints = g["patches"][dense, -1, :]
  scan = np.fromfile(shared_dir / "data" / "kitti_lidar_overlapnet_demo" / "000000.bin",
                     np.float32).reshape(-1, 4)[:, :3]
  assert scan.shape[0] == int(g["cloud_num_points"])
  published = g["descriptor"].reshape(-1, 32)[dense]
  published /= np.linalg.norm(published, axis=1, keepdims=True)
  ours = spinnet_jax.describe(scan, keypoints, model="kitti", seed=0)
  cosine = np.sum(ours * published, axis=1)
  assert cosine.mean() >= 0.97, cosine
  assert cosine.min() >= 0.9, cosine
