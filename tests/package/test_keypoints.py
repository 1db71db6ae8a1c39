"""Keypoint choice: counts, determinism, voxel spacing, FPS spread, specs and files."""

from __future__ import annotations

import numpy as np
import pytest

import spinnet_jax
from spinnet_jax import keypoints


@pytest.fixture
def cloud():
  # A dense patch and a sparse tail: random draws crowd the dense part, voxel and FPS do not.
  rng = np.random.default_rng(0)
  dense = rng.uniform(0, 0.5, size=(4000, 3)) * [1, 1, 0.1]
  sparse = rng.uniform(0, 4, size=(400, 3)) * [1, 1, 0.1] + [0.5, 0, 0]
  return np.concatenate([dense, sparse])


@pytest.mark.parametrize("method,kwargs", [("random", {}), ("voxel", {"voxel_size": 0.1}),
                                           ("fps", {})])
def test_counts_membership_and_determinism(cloud, method, kwargs):
  picked = spinnet_jax.sample_keypoints(cloud, 50, method, seed=3, **kwargs)
  assert picked.shape == (50, 3) and picked.dtype == cloud.dtype
  rows = {tuple(p) for p in cloud}
  assert all(tuple(p) in rows for p in picked)  # points of the cloud, not new ones
  assert len({tuple(p) for p in picked}) == 50  # distinct
  np.testing.assert_array_equal(picked, keypoints.sample_keypoints(cloud, 50, method, seed=3,
                                                                   **kwargs))
  assert not np.array_equal(picked, keypoints.sample_keypoints(cloud, 50, method, seed=4,
                                                               **kwargs))
  everything = keypoints.sample_keypoints(cloud[:30], 50, method, **kwargs)
  assert len(everything) <= 30 and keypoints.sample_keypoints(cloud, 0, method,
                                                              **kwargs).shape == (0, 3)


@pytest.mark.parametrize("method,kwargs", [("random", {}), ("voxel", {"voxel_size": 0.1}),
                                           ("fps", {})])
def test_every_sampler_is_nested(cloud, method, kwargs):
  """250 of a cloud's keypoints are the first 250 of its 1,000 (one seeded order per cloud), so
  a larger count describes only the new ones."""
  seed = keypoints.cloud_seed(0, cloud)
  counts = (10, 25, 100, 250) if method == "voxel" else (250, 500, 1000)
  drawn = [keypoints.sample_keypoints(cloud, k, method, seed=seed, **kwargs) for k in counts]
  for small, large in zip(drawn, drawn[1:]):
    np.testing.assert_array_equal(small, large[:len(small)])
  spec = keypoints.parse_spec(f"{method}:0.1:10" if method == "voxel" else f"{method}:10")
  assert spec.order == keypoints.parse_spec(str(spec).replace(":10", ":99")).order


def test_random_is_a_seeded_permutation_of_the_rows(cloud):
  """The draw documented in docs/api.md: the first K rows of numpy's permutation."""
  expected = cloud[np.random.default_rng(5).permutation(len(cloud))[:100]]
  np.testing.assert_array_equal(keypoints.sample_keypoints(cloud, 100, seed=5), expected)


def test_the_cloud_seed_depends_on_the_seed_and_the_points_only(cloud):
  assert keypoints.cloud_seed(0, cloud) == keypoints.cloud_seed(0, cloud.copy())
  assert keypoints.cloud_seed(0, cloud) != keypoints.cloud_seed(1, cloud)
  assert keypoints.cloud_seed(0, cloud) != keypoints.cloud_seed(0, cloud[1:])


def test_voxel_keeps_one_point_per_voxel(cloud):
  size = 0.2
  picked = keypoints.sample_keypoints(cloud, 10_000, "voxel", voxel_size=size)
  cells = np.floor((picked - cloud.min(axis=0)) / size).astype(int)
  assert len(np.unique(cells, axis=0)) == len(picked)  # never two in one voxel
  occupied = np.unique(np.floor((cloud - cloud.min(axis=0)) / size).astype(int), axis=0)
  assert len(picked) == len(occupied)  # and every occupied voxel has its point
  with pytest.raises(ValueError, match="voxel_size"):
    keypoints.sample_keypoints(cloud, 10, "voxel")


def _coverage_radius(points, picked):
  """The largest distance from a cloud point to its nearest keypoint."""
  d = np.linalg.norm(points[:, None, :] - picked[None, :, :], axis=2)
  return d.min(axis=1).max()


def test_fps_spreads_wider_than_random(cloud):
  fps = keypoints.sample_keypoints(cloud, 40, "fps", seed=0)
  spacing = np.linalg.norm(fps[:, None] - fps[None], axis=2)
  np.fill_diagonal(spacing, np.inf)
  randoms = [keypoints.sample_keypoints(cloud, 40, seed=s) for s in range(5)]
  # Farthest point sampling halves the worst-case gap of a random draw on this uneven cloud.
  assert _coverage_radius(cloud, fps) < 0.5 * min(_coverage_radius(cloud, r) for r in randoms)
  # Each new point is the farthest from those before it: the gaps never grow.
  gaps = [spacing[i, :i].min() for i in range(1, 40)]
  assert all(b <= a + 1e-6 for a, b in zip(gaps, gaps[1:]))


def test_fps_keeps_precision_far_from_the_origin(cloud):
  near = keypoints.keypoint_indices(cloud, 30, "fps", seed=1)
  far = keypoints.keypoint_indices(cloud + [4e6, 5e6, 100.0], 30, "fps", seed=1)
  np.testing.assert_array_equal(near, far)


def test_bad_arguments(cloud):
  with pytest.raises(ValueError, match="choose one of random, voxel, fps"):
    keypoints.sample_keypoints(cloud, 10, "grid")
  with pytest.raises(ValueError, match=">= 0"):
    keypoints.sample_keypoints(cloud, -1)
  with pytest.raises(ValueError, match=r"\(N, 3\)"):
    keypoints.sample_keypoints(cloud[:, :2], 10)


def test_parse_spec(tmp_path):
  assert keypoints.parse_spec("random:5000") == keypoints.KeypointSpec("random", 5000)
  assert keypoints.parse_spec("voxel:0.05:5000") == keypoints.KeypointSpec("voxel", 5000, 0.05)
  assert keypoints.parse_spec("fps:20") == keypoints.KeypointSpec("fps", 20)
  assert str(keypoints.parse_spec("voxel:0.05:5000")) == "voxel:0.05:5000"
  for bad in ("random", "voxel:5000", "fps:many", "voxel:-1:10", "nothing.txt"):
    with pytest.raises(ValueError, match="random:COUNT"):
      keypoints.parse_spec(bad)
  path = tmp_path / "kp.txt"
  path.write_text("0\n2\n")
  assert keypoints.parse_spec(str(path)).method == "file"


def test_keypoint_files(tmp_path, cloud):
  indices = tmp_path / "idx.txt"
  indices.write_text("3\n7\n11\n")
  np.testing.assert_array_equal(keypoints.read_keypoint_file(indices, cloud), cloud[[3, 7, 11]])
  coords = tmp_path / "xyz.npy"
  np.save(coords, cloud[:4])
  np.testing.assert_array_equal(keypoints.parse_spec(str(coords)).sample(cloud), cloud[:4])
  out_of_range = tmp_path / "far.txt"
  out_of_range.write_text(f"0\n{len(cloud)}\n")
  with pytest.raises(ValueError, match="out of range"):
    keypoints.read_keypoint_file(out_of_range, cloud)
  wrong = tmp_path / "two.txt"
  wrong.write_text("1 2\n3 4\n")
  with pytest.raises(ValueError, match="shape"):
    keypoints.read_keypoint_file(wrong, cloud)
