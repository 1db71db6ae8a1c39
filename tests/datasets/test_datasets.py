"""Data set readers on the real fragments, in the exact layouts users download, and their errors."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax import io
from spinnet_jax.registration import metrics
from spinnet_jax.datasets.base import DatasetLayoutError, RotatedDataset
from spinnet_jax.datasets import eth, kitti, synthetic, threedmatch

REDKITCHEN = "7-scenes-redkitchen"


@pytest.fixture(scope="module")
def data_dir(shared_dir):
  return shared_dir / "data"


@pytest.fixture(scope="module")
def layout_3dmatch(data_dir, tmp_path_factory):
  """The staged 2.5 cm fragments in SpinNet's layout, official gt.log/gt.info filtered to them."""
  return threedmatch.layout_from_predator(data_dir / "3dmatch/fragments_2p5cm",
                                          data_dir / "3dmatch/benchmarks",
                                          tmp_path_factory.mktemp("3dmatch"))


def _gt_pairs(data_dir, benchmark="3DMatch"):
  rows = [line.split() for line in (data_dir / "3dmatch/fragments_2p5cm/gt_pairs.txt").open()
          if line.startswith(benchmark + " ")]
  return {(r[1], r[2], r[3]): np.array(r[5:21], float).reshape(4, 4) for r in rows}


def test_3dmatch_layout_gives_the_62_official_pairs(layout_3dmatch, data_dir):
  dataset = threedmatch.ThreeDMatch(layout_3dmatch)
  expected = _gt_pairs(data_dir)
  assert len(dataset.pairs) == len(expected) == 62
  assert len(dataset.scenes) == 6
  for pair in dataset.pairs:
    np.testing.assert_allclose(pair.transform, expected[(pair.scene, pair.source, pair.target)])
    assert pair.information.shape == (6, 6) and pair.information[0, 0] > 0
    i, j = threedmatch.fragment_index(pair.target), threedmatch.fragment_index(pair.source)
    assert pair.registration_eligible == (j > i + 1)
  lomatch = threedmatch.ThreeDMatch(layout_3dmatch, benchmark="3DLoMatch")
  assert len(lomatch.pairs) == len(_gt_pairs(data_dir, "3DLoMatch")) == 33


def test_3dmatch_ground_truth_aligns_real_fragments(layout_3dmatch):
  dataset = threedmatch.ThreeDMatch(layout_3dmatch, scenes=[REDKITCHEN])
  pair = next(p for p in dataset.pairs if (p.source, p.target) == ("cloud_bin_1", "cloud_bin_0"))
  source, target = dataset.load_points(pair.source_key), dataset.load_points(pair.target_key)
  near_gt = synthetic.overlap_mask(source[::10], target, pair.transform).mean()
  near_identity = synthetic.overlap_mask(source[::10], target, np.eye(4)).mean()
  assert near_gt > 0.7 and near_identity < 0.3


def test_3dmatch_keypoint_files_are_used(layout_3dmatch, tmp_path):
  dataset = threedmatch.ThreeDMatch(layout_3dmatch, scenes=[REDKITCHEN])
  key = (REDKITCHEN, "cloud_bin_0")
  points = dataset.load_points(key)
  random_draw = dataset.keypoints(key, points, 50)
  assert random_draw.shape == (50, 3)
  np.testing.assert_array_equal(random_draw, dataset.keypoints(key, points, 50))  # seeded
  stored = points[::100]
  threedmatch.write_keypts_bin(
      layout_3dmatch / "intermediate-files-real" / REDKITCHEN / "cloud_bin_0.keypts.bin", stored)
  try:
    dataset = threedmatch.ThreeDMatch(layout_3dmatch, scenes=[REDKITCHEN])
    chosen = dataset.keypoints(key, points, 50)
    assert chosen.shape == (50, 3)
    assert np.isin(chosen.view([("", chosen.dtype)] * 3),
                   stored.astype(np.float32).astype(np.float64).view([("", float)] * 3)).all()
    assert dataset.keypoint_source.startswith("benchmark keypoint files")
  finally:
    (layout_3dmatch / "intermediate-files-real" / REDKITCHEN / "cloud_bin_0.keypts.bin").unlink()


def test_gt_log_round_trip(tmp_path):
  rng = np.random.default_rng(0)
  entries = [(0, 2, 5, rng.normal(size=(4, 4))), (1, 4, 5, rng.normal(size=(4, 4)))]
  threedmatch.write_gt_log(tmp_path / "gt.log", entries)
  for (i, j, n, m), (i2, j2, n2, m2) in zip(entries, threedmatch.read_gt_log(tmp_path / "gt.log")):
    assert (i, j, n) == (i2, j2, n2)
    np.testing.assert_allclose(m, m2, rtol=1e-8)
  (tmp_path / "bad.log").write_text("0 1 2\n1 0 0 0\n")
  with pytest.raises(ValueError, match="blocks"):
    threedmatch.read_gt_log(tmp_path / "bad.log")


def test_3dmatch_layout_errors(tmp_path, layout_3dmatch):
  with pytest.raises(DatasetLayoutError, match=r"fragments/<scene>/cloud_bin_<i>.ply"):
    threedmatch.ThreeDMatch(tmp_path)
  (tmp_path / "fragments" / "scene_a").mkdir(parents=True)
  with pytest.raises(DatasetLayoutError, match="gt.log"):
    threedmatch.ThreeDMatch(tmp_path, scenes=["scene_a"])
  threedmatch.write_gt_log(tmp_path / "fragments" / "scene_a-evaluation" / "gt.log",
                           [(0, 1, 2, np.eye(4))])
  with pytest.raises(DatasetLayoutError, match=r"missing, e.g. fragments/scene_a/cloud_bin_0"):
    threedmatch.ThreeDMatch(tmp_path, scenes=["scene_a"])


def test_rotated_dataset_keeps_the_ground_truth_consistent(layout_3dmatch):
  base = threedmatch.ThreeDMatch(layout_3dmatch, scenes=[REDKITCHEN])
  rotated = RotatedDataset(base, seed=3)
  for pair, moved in zip(base.pairs[:3], rotated.pairs[:3]):
    source = base.load_points(pair.source_key)[:500]
    rs = rotated.rotations[pair.source_key]
    rt = rotated.rotations[pair.target_key]
    assert not np.allclose(rs, np.eye(4))
    np.testing.assert_allclose(rotated.load_points(pair.source_key)[:500],
                               metrics.transform_points(rs, source), atol=1e-12)
    # Rotating the source and mapping it with the new truth = mapping it and rotating the target.
    np.testing.assert_allclose(metrics.transform_points(moved.transform @ rs, source),
                               metrics.transform_points(rt @ pair.transform, source), atol=1e-9)
    # The gt.info RMSE of the (rotated) ground truth is still zero, of a perturbed one the same.
    error = np.eye(4)
    error[:3, 3] = [0.05, 0.0, 0.1]
    frame = moved.information_frame
    plain = metrics.registration_rmse(pair.transform @ error, pair.transform, pair.information)
    turned = metrics.registration_rmse(moved.transform @ rs @ error @ np.linalg.inv(rs) @ frame,
                                       moved.transform @ frame, moved.information)
    assert turned == pytest.approx(plain)
  key = base.pairs[0].source_key
  np.testing.assert_allclose(
      rotated.keypoints(key, rotated.load_points(key), 20),
      metrics.transform_points(rotated.rotations[key], base.keypoints(key, base.load_points(key),
                                                                       20)), atol=1e-12)


def _write_eth_fixture(root, data_dir):
  """Two real fragments as ETH Hokuyo scans: gt.log (i=0, j=1), keypoint index files."""
  source_dir = data_dir / "3dmatch/fragments_2p5cm" / REDKITCHEN
  scene = root / "gazebo_summer"
  for index, fragment in ((0, "cloud_bin_0"), (1, "cloud_bin_1")):
    points = io.read_point_cloud(source_dir / f"{fragment}.npz")
    io.write_point_cloud(scene / f"Hokuyo_{index}.ply", points)
    (scene / "01_Keypoints").mkdir(parents=True, exist_ok=True)
    np.savetxt(scene / "01_Keypoints" / f"Hokuyo_{index}_Keypoints.txt",
               np.arange(0, len(points), 37), fmt="%d")
  transform = _gt_pairs(data_dir)[(REDKITCHEN, "cloud_bin_1", "cloud_bin_0")]
  threedmatch.write_gt_log(scene / "gt.log", [(0, 1, 2, transform)])
  return transform


def test_eth_reader_on_a_real_fixture(tmp_path, data_dir):
  transform = _write_eth_fixture(tmp_path, data_dir)
  dataset = eth.ETH(tmp_path)
  assert dataset.scenes == ["gazebo_summer"] and len(dataset.pairs) == 1
  pair = dataset.pairs[0]
  assert (pair.source, pair.target) == ("Hokuyo_1", "Hokuyo_0")
  np.testing.assert_allclose(pair.transform, transform, rtol=1e-8)
  points = dataset.load_points(pair.target_key)
  keypoints = dataset.keypoints(pair.target_key, points, 100)
  assert keypoints.shape == (100, 3)
  on_grid = np.isin(np.flatnonzero((points[:, None] == keypoints[None]).all(-1).any(-1)),
                    np.arange(0, len(points), 37))
  assert on_grid.all() and "01_Keypoints" in dataset.keypoint_source
  assert dataset.default_preset == "eth"


def test_eth_layout_errors(tmp_path, data_dir):
  with pytest.raises(DatasetLayoutError, match="Hokuyo_<i>.ply"):
    eth.ETH(tmp_path)
  _write_eth_fixture(tmp_path, data_dir)
  (tmp_path / "gazebo_summer" / "Hokuyo_1.ply").unlink()
  with pytest.raises(DatasetLayoutError, match="gazebo_summer/Hokuyo_1.ply"):
    eth.ETH(tmp_path)


def _rot_y(angle):
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _write_kitti_fixture(root, data_dir):
  """Sequence 08: 12 poses 0.95 m apart, mostly along the camera z; real scans at frames 0
  and 10."""
  seq = root / "sequences" / "08"
  (seq / "velodyne").mkdir(parents=True)
  (root / "poses").mkdir()
  scans = data_dir / "kitti_lidar_overlapnet_demo"
  (seq / "velodyne" / "000000.bin").write_bytes((scans / "000000.bin").read_bytes())
  (seq / "velodyne" / "000010.bin").write_bytes((scans / "000001.bin").read_bytes())
  poses = []
  for t in range(12):
    pose = np.eye(4)
    pose[:3, :3] = _rot_y(0.01 * t)
    pose[:3, 3] = [0.05 * t, 0.0, 0.95 * t]
    poses.append(pose)
  np.savetxt(root / "poses" / "08.txt", np.array([p[:3].ravel() for p in poses]))
  velo_to_cam = np.eye(4)
  velo_to_cam[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]  # x forward, z up -> z forward, y down
  velo_to_cam[:3, 3] = [-0.004, -0.076, -0.27]
  projection = " ".join(["7.07e+02"] + ["0"] * 11)
  lines = [f"P{i}: {projection}" for i in range(4)]
  lines.append("Tr: " + " ".join(f"{v:.9e}" for v in velo_to_cam[:3].ravel()))
  (seq / "calib.txt").write_text("\n".join(lines) + "\n")
  return np.array(poses), velo_to_cam


def test_kitti_pose_and_calibration_parsing(tmp_path, data_dir):
  poses, velo_to_cam = _write_kitti_fixture(tmp_path, data_dir)
  np.testing.assert_allclose(kitti.read_poses(tmp_path / "poses/08.txt"), poses, atol=1e-12)
  calib = kitti.read_calibration(tmp_path / "sequences/08/calib.txt")
  np.testing.assert_allclose(calib["Tr"], velo_to_cam)
  assert calib["P0"].shape == (3, 4)
  velo = kitti.velodyne_poses(poses, velo_to_cam)
  # A Velodyne point seen in scan 0, moved into scan 10's frame, is the same world point.
  point = np.array([5.0, 1.0, 0.5, 1.0])
  moved = kitti.relative_transform(velo, 0, 10) @ point
  np.testing.assert_allclose(velo[10] @ moved, velo[0] @ point, atol=1e-12)


def test_kitti_reader_on_a_real_fixture(tmp_path, data_dir):
  poses, velo_to_cam = _write_kitti_fixture(tmp_path, data_dir)
  dataset = kitti.KITTIOdometry(tmp_path, sequences=[8])
  assert [(p.scene, p.source, p.target) for p in dataset.pairs] == [("08", "000000", "000010")]
  velo = poses @ velo_to_cam
  np.testing.assert_allclose(dataset.pairs[0].transform, np.linalg.inv(velo[10]) @ velo[0],
                             atol=1e-12)
  points = dataset.load_points(("08", "000000"))
  assert points.shape == (124668, 3)
  assert dataset.success_criterion == "rte_rre" and "no icp/ cache" in dataset.ground_truth
  refined = np.eye(4)
  refined[0, 3] = 10.0
  (tmp_path / "icp").mkdir()
  np.save(tmp_path / "icp" / "8_0_10.npy", refined)
  dataset = kitti.KITTIOdometry(tmp_path, sequences=[8])
  np.testing.assert_array_equal(dataset.pairs[0].transform, refined)
  assert "ICP-refined" in dataset.ground_truth


def test_kitti_pair_rule_and_known_bad_pair():
  positions = np.zeros((40, 3))
  positions[:, 2] = np.arange(40) * 2.5
  # From frame 0 the first frame more than 10 m away is 5 (12.5 m): the pair is (0, 4).
  assert kitti.test_pair_frames(positions)[:3] == [(0, 4), (5, 9), (10, 14)]
  assert kitti.test_pair_frames(positions, frames=[0, 1, 2, 3, 5, 9]) == [(1, 5)]
  assert (8, 15, 58) in kitti.KNOWN_BAD_PAIRS


def test_kitti_layout_errors(tmp_path):
  with pytest.raises(DatasetLayoutError, match=r"poses/08.txt.*sequences/<seq>/velodyne"):
    kitti.KITTIOdometry(tmp_path, sequences=[8])


@pytest.fixture(scope="module")
def small_synthetic():
  return synthetic.SyntheticIndoor(synthetic.SyntheticConfig(num_scenes=1, image_size=(160, 120)),
                                   seed=5)


def test_synthetic_is_deterministic_and_seeded(small_synthetic):
  again = synthetic.SyntheticIndoor(small_synthetic.config, seed=5)
  other = synthetic.SyntheticIndoor(small_synthetic.config, seed=6)
  key = small_synthetic.fragments[0]
  np.testing.assert_array_equal(small_synthetic.load_points(key), again.load_points(key))
  assert [p.name for p in small_synthetic.pairs] == [p.name for p in again.pairs]
  for a, b in zip(small_synthetic.pairs, again.pairs):
    np.testing.assert_array_equal(a.transform, b.transform)
  assert other.load_points(other.fragments[0]).shape != small_synthetic.load_points(key).shape


def test_synthetic_fragments_look_like_3dmatch(small_synthetic):
  assert small_synthetic.pairs, "the default camera path must give overlapping pairs"
  for key in small_synthetic.fragments:
    points = small_synthetic.load_points(key)
    # Camera frame, z forward: every point is in front of the sensor at the origin, within range.
    assert (points[:, 2] > 0).all() and np.linalg.norm(points, axis=1).max() < 6.0
    assert len(points) > 2000
  for pair in small_synthetic.pairs:
    assert pair.overlap >= 0.3 and pair.information[0, 0] > 0
    source = small_synthetic.load_points(pair.source_key)
    target = small_synthetic.load_points(pair.target_key)
    assert synthetic.overlap_mask(source, target, np.eye(4)).mean() < pair.overlap
    assert metrics.rotation_error_deg(pair.transform, np.eye(4)) > 5.0


@pytest.fixture(scope="module")
def small_lidar():
  from spinnet_jax.datasets import synthetic_lidar  # pylint: disable=g-import-not-at-top
  return synthetic_lidar.SyntheticLidar(synthetic_lidar.SyntheticLidarConfig(
      scans_per_scene=2, azimuth_steps=600), seed=3)


def test_synthetic_lidar_scans_are_sweeps_in_firing_order(small_lidar):
  from spinnet_jax.datasets import synthetic_lidar  # pylint: disable=g-import-not-at-top
  assert small_lidar.scenes == ["forest_3_1", "street_3_0"]
  assert small_lidar.success_criterion == "rte_rre" and small_lidar.default_preset == "kitti"
  points = small_lidar.load_points(small_lidar.fragments[0])
  azimuth = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * np.pi)
  # Stored firing by firing: the azimuth only grows along the file (a Velodyne sweep).
  assert np.all(np.diff(azimuth) > -1e-6)
  elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1)))
  assert -25.5 < elevation.min() and elevation.max() < 2.5
  for pair in small_lidar.pairs:
    assert np.linalg.norm(pair.transform[:3, 3]) >= synthetic_lidar.MIN_SPACING
    source = small_lidar.load_points(pair.source_key)[::10]
    source = source[source[:, 2] > -1.0]  # off the ground, which overlaps under any shift
    target = small_lidar.load_points(pair.target_key)
    near = synthetic.overlap_mask(source, target, pair.transform, distance=0.15).mean()
    unaligned = synthetic.overlap_mask(source, target, np.eye(4), distance=0.15).mean()
    assert near > 0.15 and near > 2 * unaligned, (near, unaligned)  # the ground truth aligns
  again = synthetic_lidar.SyntheticLidar(small_lidar.config, seed=3)
  np.testing.assert_array_equal(again.load_points(again.fragments[1]),
                                small_lidar.load_points(small_lidar.fragments[1]))
  with pytest.raises(ValueError, match="at least 10 m"):
    synthetic_lidar.SyntheticLidarConfig(spacing=5.0)


def test_synthetic_lidar_keypoints_are_shared_surface_samples(small_lidar):
  for pair in small_lidar.pairs:
    source = small_lidar.keypoints(pair.source_key, small_lidar.load_points(pair.source_key), 200)
    target = small_lidar.keypoints(pair.target_key, small_lidar.load_points(pair.target_key), 200)
    assert len(source) == len(target) == 200 and len(np.unique(source, axis=0)) == 200
    moved = source @ pair.transform[:3, :3].T + pair.transform[:3, 3]
    nearest = np.min(np.linalg.norm(moved[:, None] - target[None], axis=-1), axis=1)
    assert np.mean(nearest < 0.1) > 0.15  # counterparts exist, unlike 200 random scan points
  assert small_lidar.has_keypoint_file(small_lidar.fragments[0])
