"""Point cloud reading: every supported format round-trips, and bad files fail with clear errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from spinnet_jax import io


@pytest.fixture
def points():
  rng = np.random.default_rng(0)
  return rng.uniform(-1.0, 3.0, size=(200, 3))


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npz", ".npy"])
def test_round_trip(tmp_path, points, suffix):
  path = io.write_point_cloud(tmp_path / f"cloud{suffix}", points)
  read = io.read_point_cloud(path)
  assert read.shape == (200, 3) and read.dtype == np.float64
  # .npz stores float32 (like the staged data); open3d writes float64.
  atol = 1e-6 if suffix == ".npz" else 1e-12
  np.testing.assert_allclose(read, points, atol=atol)


def test_kitti_bin_drops_reflectance(tmp_path, points):
  scan = np.concatenate([points, np.full((200, 1), 0.5)], axis=1).astype(np.float32)
  scan.tofile(tmp_path / "000000.bin")
  np.testing.assert_allclose(io.read_point_cloud(tmp_path / "000000.bin"), points, atol=1e-6)


def test_kitti_bin_with_wrong_size(tmp_path):
  (tmp_path / "bad.bin").write_bytes(b"\0" * 20)
  with pytest.raises(io.PointCloudError, match="multiple of 16 bytes"):
    io.read_point_cloud(tmp_path / "bad.bin")


def _legacy_torch_save(path, array):
  # What torch.save(_use_new_zipfile_serialization=False) writes for a numpy array.
  with open(path, "wb") as f:
    pickle.dump(0x1950a86a20f9469cfc6c, f, protocol=2)
    pickle.dump(1001, f, protocol=2)
    pickle.dump({"protocol_version": 1001, "little_endian": True}, f, protocol=2)
    pickle.dump(array, f, protocol=2)
    pickle.dump([], f, protocol=2)


def test_predator_pth(tmp_path, points):
  _legacy_torch_save(tmp_path / "cloud_bin_0.pth", points)
  np.testing.assert_array_equal(io.read_point_cloud(tmp_path / "cloud_bin_0.pth"), points)


def test_pth_refuses_code(tmp_path):
  with open(tmp_path / "evil.pth", "wb") as f:
    for header in (1, 2, 3):
      pickle.dump(header, f, protocol=2)
    pickle.dump(print, f, protocol=2)  # any global outside numpy must be refused
  with pytest.raises(io.PointCloudError, match="not allowed"):
    io.read_point_cloud(tmp_path / "evil.pth")


def test_real_predator_pth_matches_npz(shared_dir):
  folder = shared_dir / "data/3dmatch/fragments_2p5cm/7-scenes-redkitchen"
  pth = io.read_point_cloud(folder / "cloud_bin_0.pth")
  npz = io.read_point_cloud(folder / "cloud_bin_0.npz")
  assert pth.shape == (18977, 3)
  np.testing.assert_allclose(pth, npz, atol=1e-6)


def test_real_pcd_and_kitti(shared_dir):
  pcd = io.read_point_cloud(shared_dir / "data/3dmatch/fullres/7-scenes-redkitchen/cloud_bin_7.pcd")
  assert pcd.shape == (246311, 3)
  scan = io.read_point_cloud(shared_dir / "data/kitti_lidar_overlapnet_demo/000000.bin")
  assert scan.shape == (124668, 3)


def test_missing_file(tmp_path):
  with pytest.raises(FileNotFoundError, match="not found"):
    io.read_point_cloud(tmp_path / "nope.ply")


@pytest.mark.parametrize("content", [b"", b"ply\nformat ascii 1.0\nelement vertex 0\n"
                                     b"property float x\nproperty float y\nproperty float z\n"
                                     b"end_header\n"])
def test_empty_cloud(tmp_path, content):
  (tmp_path / "empty.ply").write_bytes(content)
  with pytest.raises(io.PointCloudError, match="empty"):
    io.read_point_cloud(tmp_path / "empty.ply")


def test_empty_array(tmp_path):
  np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
  with pytest.raises(io.PointCloudError, match="empty point cloud"):
    io.read_point_cloud(tmp_path / "empty.npy")


@pytest.mark.parametrize("name", ["garbage.ply", "garbage.pcd", "garbage.npz", "garbage.npy",
                                  "garbage.pth"])
def test_unreadable_file(tmp_path, name):
  (tmp_path / name).write_bytes(b"this is not a point cloud at all\n" * 10)
  with pytest.raises(io.PointCloudError, match="not|could not"):
    io.read_point_cloud(tmp_path / name)


def test_unsupported_suffix(tmp_path):
  (tmp_path / "cloud.obj").write_text("v 0 0 0\n")
  with pytest.raises(io.PointCloudError, match="unsupported point cloud format"):
    io.read_point_cloud(tmp_path / "cloud.obj")


def test_wrong_shape(tmp_path):
  np.save(tmp_path / "flat.npy", np.zeros(12))
  with pytest.raises(io.PointCloudError, match=r"\(N, 3\)"):
    io.read_point_cloud(tmp_path / "flat.npy")


def test_non_finite_points_are_dropped(tmp_path, points):
  points[5] = np.nan
  np.save(tmp_path / "nan.npy", points)
  read = io.read_point_cloud(tmp_path / "nan.npy")
  assert read.shape == (199, 3) and np.isfinite(read).all()


def test_transform_round_trip(tmp_path):
  transform = np.eye(4)
  transform[:3, 3] = [1.0, -2.0, 0.5]
  io.write_transform(tmp_path / "T.txt", transform)
  np.testing.assert_array_equal(io.read_transform(tmp_path / "T.txt"), transform)
