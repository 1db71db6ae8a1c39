"""evaluate.py as a user meets it: the default run's outputs, --help, and one line per
user error."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from helpers import REPO_ROOT as REPO

NOISE = ("Traceback", "Unable to initialize backend", "font cache")


def _evaluate_py(*args, cwd, home=None):
  env = dict(os.environ)
  if home is not None:
    env["SPINNET_JAX_HOME"] = str(home)
  return subprocess.run([sys.executable, str(REPO / "evaluate.py"), *map(str, args)], env=env,
                        capture_output=True, text=True, timeout=1200, cwd=cwd)


def _assert_user_error(result, *fragments):
  """Exit 2, the message on one `evaluate.py: error:` line naming the fix, no traceback."""
  assert result.returncode == 2, result.stderr[-3000:]
  assert "Traceback" not in result.stderr
  errors = [line for line in result.stderr.splitlines() if line.startswith("evaluate.py: error:")]
  assert len(errors) == 1, result.stderr[-3000:]
  for fragment in fragments:
    assert fragment in errors[0], errors[0]


@pytest.mark.slow
def test_default_run_writes_a_run_folder_with_both_descriptors(tmp_path, weights_home):
  # The README's `python evaluate.py`, cut to two pairs and few keypoints so that it stays short.
  result = _evaluate_py("--max_pairs", 2, "--num_keypoints", 24, "--ransac_iterations", 2000,
                        "--cache_dir", tmp_path / "cache", cwd=tmp_path, home=weights_home)
  assert result.returncode == 0, result.stderr[-3000:]
  for noise in NOISE:
    assert noise not in result.stdout + result.stderr
  table = result.stdout
  assert "SpinNet (3dmatch)" in table and "FPFH (r = 0.3 m)" in table
  assert "FMR: feature matching recall" in table and "tau_2 = 0.05" in table
  assert "56e16bc4" not in table and "|3dmatch|" not in table  # the cache key stays in the JSON
  runs = list((tmp_path / "results").glob("synthetic-*"))
  assert len(runs) == 1
  run = runs[0]
  assert f"to {pathlib.Path('results') / run.name}/" in table  # where the outputs are
  spinnet = json.loads((run / "results.json").read_text())
  fpfh = json.loads((run / "results_fpfh.json").read_text())
  assert spinnet["protocol"]["descriptor"].startswith("spinnet:official 3DMatch_best.pkl")
  assert fpfh["protocol"]["descriptor"].startswith("fpfh")
  assert [p["source"] for p in spinnet["pairs"]] == [p["source"] for p in fpfh["pairs"]]
  assert len(spinnet["pairs"]) == 2
  assert {p.name for p in run.glob("*.png")} == {"fmr_over_tau_1.png", "fmr_over_tau_2.png"}
  assert (run / "table.txt").read_text().strip() in table
  assert "mean" in table and spinnet["timing"]["cached_fragments"] == 0
  # Again with another threshold: the cache is keyed by what describes (not by the thresholds),
  # so both descriptors read every fragment from it.
  rerun = _evaluate_py("--max_pairs", 2, "--num_keypoints", 24, "--ransac_iterations", 2000,
                       "--tau_1", 0.2, "--cache_dir", tmp_path / "cache",
                       "--run_dir", tmp_path / "again", cwd=tmp_path, home=weights_home)
  assert rerun.returncode == 0, rerun.stderr[-3000:]
  assert "from the descriptor cache" in rerun.stdout and "--nocache" in rerun.stdout
  for name in ("results.json", "results_fpfh.json"):
    timing = json.loads((tmp_path / "again" / name).read_text())["timing"]
    assert timing["fragments"] > 0 and timing["cached_fragments"] == timing["fragments"], name


def test_help_lists_layouts_and_exits_0(tmp_path):
  result = _evaluate_py("--help", cwd=tmp_path)
  assert result.returncode == 0
  text = result.stdout
  assert "--data_dir" in text and "--keypoints" in text
  assert "Hokuyo_<i>.ply" in text and "cloud_bin_<i>.ply" in text and "velodyne" in text
  # The docstring's shell continuations survive as written.
  assert "--num_keypoints 5000 \\\n" in text
  words = " ".join(text.split())  # absl wraps the flag help at its own width
  assert "--precision: <float32|bfloat16>" in words and "bfloat16 (opt-in, for GPUs" in words
  assert "cosine ~0.9999" in words


def test_dataset_without_data_dir(tmp_path):
  _assert_user_error(_evaluate_py("--dataset", "eth", cwd=tmp_path),
                     "needs --data_dir", "Hokuyo_<i>.ply", "3DSmoothNet")


def test_folder_in_the_wrong_layout(tmp_path):
  (tmp_path / "data" / "somewhere").mkdir(parents=True)
  _assert_user_error(_evaluate_py("--dataset", "3dmatch", "--data_dir", tmp_path / "data",
                                  "--descriptor", "fpfh", cwd=tmp_path),
                     "does not match the 3DMatch layout", "fragments/<scene>/cloud_bin_<i>.ply")


def test_unreadable_fragment_and_verbose_traceback(tmp_path):
  scene = tmp_path / "data" / "fragments" / "my-scene"
  scene.mkdir(parents=True)
  (scene / "cloud_bin_0.ply").write_bytes(b"\x00 this is not a ply file" * 10)
  np.savez(scene / "cloud_bin_1.npz", points=np.zeros((10, 3), np.float32))
  gt = tmp_path / "data" / "fragments" / "my-scene-evaluation"
  gt.mkdir()
  # gt.log's "1 0" pair: fragment 0 (the unreadable one) is the source, read first.
  (gt / "gt.log").write_text("1 0 2\n" + "\n".join(" ".join(r) for r in np.eye(4).astype(str)))
  args = ("--dataset", "3dmatch", "--data_dir", tmp_path / "data", "--descriptor", "fpfh",
          "--nocache")
  _assert_user_error(_evaluate_py(*args, cwd=tmp_path), "cloud_bin_0.ply", "could not be read")
  verbose = _evaluate_py(*args, "--verbose", cwd=tmp_path)
  assert verbose.returncode == 2 and "Traceback" in verbose.stderr


def test_missing_weights_offline(tmp_path):
  # An empty weights cache and no way to download: the message says where to put the file.
  env_home = tmp_path / "home"
  env_home.mkdir()
  result = _evaluate_py("--descriptor", "spinnet", "--max_pairs", 1, cwd=tmp_path, home=env_home)
  if result.returncode == 0:
    pytest.skip("this machine could download the weights")
  _assert_user_error(result, "3DMatch_best.pkl", str(env_home))


def test_bad_keypoints_and_descriptor(tmp_path):
  _assert_user_error(_evaluate_py("--keypoints", "voxel:5000", "--descriptor", "fpfh",
                                  cwd=tmp_path), "voxel:VOXEL_SIZE:COUNT")
  _assert_user_error(_evaluate_py("--descriptor", "spinnet,shot", cwd=tmp_path),
                     "choose among spinnet, fpfh")


def test_sc2_is_refused_under_the_published_protocol(tmp_path):
  _assert_user_error(_evaluate_py("--protocol", "published", "--estimator", "sc2", "--descriptor",
                                  "fpfh", cwd=tmp_path), "--estimator sc2 needs --protocol default")


def test_unknown_precision(tmp_path):
  _assert_user_error(_evaluate_py("--precision", "float16", "--descriptor", "fpfh", cwd=tmp_path),
                     "--precision float16", "float32 or bfloat16")


def test_quiet_startup_drops_only_the_two_noise_lines():
  code = ("import logging; logging.basicConfig(); from spinnet_jax.cli import common as cli; "
          "cli.quiet_startup_noise(); "
          "logging.getLogger('matplotlib.font_manager').warning("
          "'Matplotlib is building the font cache; this may take a moment.'); "
          "bridge = logging.getLogger('jax._src.xla_bridge'); "
          "bridge.info(\"Unable to initialize backend 'tpu': no libtpu\"); "
          "bridge.warning(\"Unable to initialize backend 'cuda': driver too old\"); "
          "bridge.warning('An NVIDIA GPU may be present on this machine')")
  result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, check=True)
  assert "font cache" not in result.stderr and "'tpu'" not in result.stderr
  # A GPU that fails to start, or one JAX cannot use, is still reported.
  assert "'cuda': driver too old" in result.stderr and "NVIDIA GPU" in result.stderr


def test_train_py_user_error_is_one_line(tmp_path):
  # The full 3DMatch config without its data folder: one line that names the flag to set.
  result = subprocess.run([sys.executable, str(REPO / "train.py"), "--config",
                           str(REPO / "configs" / "3dmatch.py"), "--workdir", tmp_path / "run"],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
  assert result.returncode == 2, result.stderr[-3000:]
  assert "Traceback" not in result.stderr and "Unable to initialize backend" not in result.stderr
  assert "train.py: error:" in result.stderr and "--config.data.root" in result.stderr
