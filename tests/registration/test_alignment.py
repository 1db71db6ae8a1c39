"""RANSAC, ICP and FPFH through open3d, and the spinnet-register command."""

from __future__ import annotations

import importlib.util
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from spinnet_jax import io
from spinnet_jax.registration import alignment, metrics, pipeline
from spinnet_jax.registration import clouds as clouds_lib
from spinnet_jax.cli import register as cli
from spinnet_jax.datasets.base import random_rotation
from helpers import REPO_ROOT

REDKITCHEN = "data/3dmatch/fragments_2p5cm/7-scenes-redkitchen"


def _transform(rotation, translation):
  out = np.eye(4)
  out[:3, :3], out[:3, 3] = rotation, translation
  return out


@pytest.fixture
def cloud():
  rng = np.random.default_rng(0)
  return rng.uniform(-1, 1, size=(400, 3)) * [2.0, 1.5, 1.0] + [0, 0, 2.5]


def test_ransac_recovers_a_transform_among_outliers(cloud):
  truth = _transform(random_rotation(1), (0.3, -0.5, 0.2))
  target = metrics.transform_points(truth, cloud)
  rng = np.random.default_rng(1)
  matches = np.stack([np.arange(400), np.arange(400)], axis=1)
  wrong = rng.random(400) < 0.6  # 60 % outliers
  matches[wrong, 1] = rng.integers(0, 400, size=wrong.sum())
  result = alignment.ransac_on_correspondences(cloud, target, matches, distance_threshold=0.02)
  assert metrics.rotation_error_deg(result.transform, truth) < 1e-3
  assert metrics.translation_error(result.transform, truth) < 1e-4
  # open3d scores the estimate by nearest neighbours among the target keypoints, not by the
  # putative matches: every moved source keypoint lands on its target twin here.
  assert result.fitness == pytest.approx(1.0)
  again = alignment.ransac_on_correspondences(cloud, target, matches, distance_threshold=0.02)
  np.testing.assert_array_equal(result.transform, again.transform)  # seeded


def test_ransac_with_too_few_matches_returns_identity(cloud):
  result = alignment.ransac_on_correspondences(cloud, cloud, np.array([[0, 0], [1, 1]]),
                                               distance_threshold=0.05)
  np.testing.assert_array_equal(result.transform, np.eye(4))
  assert result.fitness == 0.0 and result.num_matches == 2


def test_icp_refines_a_close_estimate(shared_dir):
  points = io.read_point_cloud(shared_dir / REDKITCHEN / "cloud_bin_0.npz")[::4]
  truth = _transform(np.eye(3), (0.03, -0.02, 0.01))
  start = np.eye(4)
  result = alignment.refine_with_icp(points, metrics.transform_points(truth, points), start,
                                     distance_threshold=0.1)
  assert metrics.translation_error(result.transform, truth) < 0.005
  assert result.fitness > 0.95


def test_fpfh_is_invariant_to_moving_the_cloud_and_sensor(shared_dir):
  points = io.read_point_cloud(shared_dir / REDKITCHEN / "cloud_bin_0.npz")
  keypoints = points[::800]
  motion = _transform(random_rotation(4), (0.5, 1.0, -0.3))
  base = alignment.fpfh_descriptors(points, keypoints, support_radius=0.3)
  moved = alignment.fpfh_descriptors(
      metrics.transform_points(motion, points), metrics.transform_points(motion, keypoints),
      support_radius=0.3, sensor_origin=motion[:3, 3])
  assert base.shape == (len(keypoints), 33)
  np.testing.assert_allclose(np.linalg.norm(base, axis=1), 1.0, rtol=1e-5)
  # Float rounding moves a few neighbours across the search radius, so compare histograms.
  cosine = np.sum(moved * base, axis=1)
  assert cosine.min() > 0.98 and cosine.mean() > 0.995
  assert alignment.fpfh_descriptors(points, np.zeros((0, 3)), support_radius=0.3).shape == \
      (0, 33)


def test_registration_is_the_only_open3d_pipelines_user():
  import pathlib  # pylint: disable=g-import-not-at-top
  package = pathlib.Path(alignment.__file__).parent.parent
  users = [p.relative_to(package).as_posix() for p in package.rglob("*.py")
           if p.relative_to(package).as_posix() != "registration/alignment.py"
           and "pipelines" in p.read_text()]
  assert not users, ("open3d's registration pipelines are used outside registration/alignment.py: "
                     f"{users}")


def test_scale_warning_names_the_likely_unit():
  # Dense enough for the spacing check (20,000 points in a 5 m room: 0.1 R apart at 0.3 m).
  room = np.random.default_rng(0).uniform(0, 1, size=(20000, 3)) * [5.0, 4.0, 2.5]
  assert cli.scale_warning(room, 0.3) is None
  assert "centimetres: divide the coordinates by 100" in cli.scale_warning(room * 100, 0.3)
  assert "millimetres: divide the coordinates by 1000" in cli.scale_warning(room * 1000, 0.3)
  small = cli.scale_warning(room / 1000, 0.3)
  assert "under two support radii" in small and "kilometres: multiply" in small
  assert cli.scale_warning(room * 5, 2.0) is None  # a 25 m scan for the KITTI radius
  tiny = cli.scale_warning(room * 0.05, 2.0)  # a 25 cm object given to the KITTI preset
  assert "under two support radii" in tiny and "smaller radius" in tiny


def _run_register(*args):
  return subprocess.run([sys.executable, "-m", "spinnet_jax.cli.register", *map(str, args)],
                        capture_output=True, text=True, timeout=3000)


def test_benchmarks_run_modules_that_exist():
  # benchmarks/storage/faults.py once ran `-m spinnet_jax.register` after the command had moved
  # (spinnet_jax.register is now a function): the import error was graded as a silent fault.
  benchmarks = REPO_ROOT / "benchmarks"
  modules = {m for path in benchmarks.rglob("*.py")
             for m in re.findall(r'"-m",\s*"([\w.]+)"', path.read_text())}
  assert "spinnet_jax.cli.register" in modules
  assert [m for m in sorted(modules) if importlib.util.find_spec(m) is None] == []


def test_register_takes_a_precision_and_refuses_unknown_ones(tmp_path):
  assert "--precision {float32,bfloat16}" in cli._parser().format_help()
  result = _run_register(tmp_path / "a.ply", tmp_path / "b.ply", "--precision", "float16")
  errors = [line for line in result.stderr.splitlines()
            if line.startswith("spinnet-register: error:")]
  assert result.returncode == 2 and len(errors) == 1, result.stderr[-2000:]
  assert "--precision" in errors[0] and "bfloat16" in errors[0] and "Traceback" not in result.stderr
  with pytest.raises(ValueError, match="precision must be one of"):
    pipeline.register(np.zeros((10, 3)), np.zeros((10, 3)), precision="half")


def test_register_reports_bad_inputs_clearly(tmp_path, shared_dir):
  good = shared_dir / REDKITCHEN / "cloud_bin_0.npz"
  result = _run_register(tmp_path / "missing.ply", good)
  assert result.returncode == 2 and "not found" in result.stderr and "missing.ply" in result.stderr
  empty = tmp_path / "empty.npy"
  np.save(empty, np.zeros((0, 3)))
  result = _run_register(empty, good)
  assert result.returncode == 2 and "empty point cloud" in result.stderr
  garbage = tmp_path / "scan.ply"
  garbage.write_bytes(b"\x00\x01 not a ply file" * 20)
  result = _run_register(good, garbage)
  assert result.returncode == 2 and "could not be read" in result.stderr
  result = _run_register(good, tmp_path / "scan.xyzw")
  assert result.returncode == 2


def test_register_help():
  result = _run_register("--help")
  assert result.returncode == 0 and "--plot" in result.stdout and "--preset" in result.stdout


def _redkitchen_pair(shared_dir):
  """Fragment 1 (source), fragment 0 (target) and gt.log (0, 1)'s transform between them."""
  rows = [line.split() for line in (shared_dir / "data/3dmatch/fullres/gt_pairs.txt").open()
          if line.startswith("7-scenes-redkitchen/cloud_bin_1 7-scenes-redkitchen/cloud_bin_0 ")]
  return (shared_dir / REDKITCHEN / "cloud_bin_1.pth", shared_dir / REDKITCHEN / "cloud_bin_0.npz",
          np.array(rows[0][2:18], float).reshape(4, 4))


@pytest.fixture(scope="module")
def redkitchen_cache(tmp_path_factory):
  """One descriptor cache for the real pair's tests: the first to run describes both clouds
  (random:128, seed 0), the others read them, by the function or by spinnet-register, which key
  the cache the same way."""
  return tmp_path_factory.mktemp("redkitchen_cache")


@pytest.mark.slow
def test_register_function_aligns_a_real_3dmatch_pair(shared_dir, weights_home, redkitchen_cache):
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  source, target, truth = _redkitchen_pair(shared_dir)
  clouds = io.read_point_cloud(source), io.read_point_cloud(target)
  cache = redkitchen_cache
  result = spinnet_jax.register(*clouds, keypoints="random:128", cache_dir=cache)
  # Measured at 128 keypoints: RRE 0.39 deg, RTE 1.3 cm after ICP, 46 matches (at 250: 0.39 deg,
  # 1.3 cm, 79 matches, for twice the patches).
  assert metrics.rotation_error_deg(result.transform, truth) < 3.0
  assert metrics.translation_error(result.transform, truth) < 0.05
  assert result.fitness > 0.5 and result.num_matches >= 3
  assert result.source_keypoints.shape == (128, 3)
  assert result.verdict.about == "this transform" and result.verdict.estimator == "sc2"
  assert "with the SC2 estimate" in result.verdict.line() and "RANSAC" not in result.verdict.line()
  # Fragments in their cameras' frames (the sensor at the origin): the right transform puts few
  # points in either camera's free space (reconstruct rejects edges above 0.08).
  assert 0.0 <= result.verdict.figures["free_space_share"] < 0.08
  # Without ICP the verdict still reads the point-to-point refinement it was fitted on (the same
  # figures and probability), and says that it is about that refinement, not the estimate.
  raw = spinnet_jax.register(*clouds, keypoints="random:128", cache_dir=cache, icp=False)
  np.testing.assert_array_equal(raw.transform, result.estimate)
  assert raw.verdict.probability == pytest.approx(result.verdict.probability, abs=1e-9)
  assert "point-to-point ICP refinement" in raw.verdict.about and "about" in raw.verdict.line()
  plane = spinnet_jax.register(*clouds, keypoints="random:128", cache_dir=cache,
                               icp="point_to_plane")
  assert plane.verdict.probability == pytest.approx(result.verdict.probability, abs=1e-9)
  assert "point-to-plane" in plane.verdict.about


@pytest.mark.slow
def test_register_cli_aligns_and_writes_its_outputs(tmp_path, shared_dir, weights_home,
                                                    redkitchen_cache):
  source, target, truth = _redkitchen_pair(shared_dir)
  io.write_transform(tmp_path / "gt.txt", truth)
  result = _run_register(source, target, "--keypoints", "random:128", "--sensor", "0,0,0",
                         "--out", tmp_path / "T.txt", "--plot", tmp_path / "before_after.png",
                         "--save_aligned", tmp_path / "aligned.ply",
                         "--ground_truth", tmp_path / "gt.txt", "--cache_dir", redkitchen_cache)
  assert result.returncode == 0, result.stderr[-3000:]
  assert "Traceback" not in result.stderr and "Unable to initialize backend" not in result.stderr
  estimate = io.read_transform(tmp_path / "T.txt")
  assert metrics.rotation_error_deg(estimate, truth) < 3.0
  assert metrics.translation_error(estimate, truth) < 0.05
  assert "RRE" in result.stdout and "fitness" in result.stdout
  assert (tmp_path / "before_after.png").stat().st_size > 10_000
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  aligned = o3d.io.read_point_cloud(str(tmp_path / "aligned.ply"))
  assert len(aligned.points) == len(io.read_point_cloud(source)) + len(io.read_point_cloud(target))
  assert len(np.unique(np.asarray(aligned.colors).round(3), axis=0)) == 2


@pytest.mark.slow
def test_register_failure_exits_1_with_advice(tmp_path, shared_dir, weights_home):
  # Two keypoints per cloud give at most two matches: RANSAC cannot run, and the command says so
  # rather than printing the identity with exit 0.
  source, target, _ = _redkitchen_pair(shared_dir)
  for name in ("src.txt", "tgt.txt"):
    (tmp_path / name).write_text("0\n100\n")
  result = _run_register(source, target, "--keypoints",
                         f"{tmp_path / 'src.txt'},{tmp_path / 'tgt.txt'}", "--out",
                         tmp_path / "T.txt")
  assert result.returncode == 1, result.stderr[-3000:]
  assert "Traceback" not in result.stderr
  # SC2 (the default) reads the nearest descriptors both ways, not the mutual matches.
  assert "SC2 found no consensus among" in result.stderr
  assert "more keypoints" in result.stderr and not (tmp_path / "T.txt").exists()


def test_register_function_errors(cloud):
  with pytest.raises(ValueError, match="one file cannot hold"):
    clouds_lib.keypoint_pair(__file__, cloud, cloud, 0)
  with pytest.raises(ValueError, match="spec string"):
    clouds_lib.keypoint_pair(5, cloud, cloud, 0)
  with pytest.raises(ValueError, match="sensor must be"):
    clouds_lib.sensors([1.0, 2.0])
  both = clouds_lib.sensors([1.0, 2.0, 3.0])
  np.testing.assert_array_equal(both[0], both[1])


def test_register_cli_argument_errors(tmp_path, shared_dir):
  good = shared_dir / REDKITCHEN / "cloud_bin_0.npz"
  result = _run_register(good, good, "--sensor", "1,2")
  assert result.returncode == 2 and "x,y,z" in result.stderr
  result = _run_register(good, good, "--save_aligned", tmp_path / "out.txt")
  assert result.returncode == 2 and ".ply or .pcd" in result.stderr
  assert "Traceback" not in result.stderr
  result = _run_register(good, good, "--keypoints", "random:10", "--num_keypoints", "10")
  assert result.returncode == 2 and "not both" in result.stderr


def test_import_stays_free_of_open3d():
  code = ("import sys, spinnet_jax; assert 'open3d' not in sys.modules; "
          "assert callable(spinnet_jax.sample_keypoints); spinnet_jax.register; "
          "assert 'open3d' not in sys.modules")
  subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
