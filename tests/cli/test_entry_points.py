"""What a user meets on the three commands: one error line for a bad command line, --help texts,
plain log lines, --scale, and the checkout's ignores and README (issue 20's frictions)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest

from spinnet_jax.registration import metrics
from spinnet_jax.cli import register as cli
from helpers import REPO_ROOT as REPO

ABSL_LINE = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\]")
PLAIN_LINE = re.compile(r"^\d\d:\d\d:\d\d (INFO|WARNING|ERROR|DEBUG) \S")

COMMANDS = {"train.py": [str(REPO / "train.py")], "evaluate.py": [str(REPO / "evaluate.py")],
            "spinnet-register": ["-m", "spinnet_jax.cli.register"],
            "spinnet-describe": ["-m", "spinnet_jax.cli.describe"]}


def _run(command, *args, cwd=None, home=None):
  env = dict(os.environ)
  if home is not None:
    env["SPINNET_JAX_HOME"] = str(home)
  return subprocess.run([sys.executable, *COMMANDS[command], *map(str, args)], env=env,
                        capture_output=True, text=True, timeout=600, cwd=cwd)


def _one_error_line(result, prog, *fragments):
  assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
  assert "Traceback" not in result.stderr and "FATAL" not in result.stderr, result.stderr[-3000:]
  errors = [line for line in result.stderr.splitlines() if line.startswith(f"{prog}: error:")]
  assert len(errors) == 1, result.stderr[-3000:]
  assert len(result.stderr.strip().splitlines()) <= 2, result.stderr  # the line, maybe a hint
  for fragment in fragments:
    assert fragment in errors[0], errors[0]


@pytest.mark.parametrize("args,fragments", [
    (("--dataset", "3dmach"), ("--dataset=3dmach", "3dmatch")),
    (("--frobnicate",), ("frobnicate",)),
    (("--num_keypoints", "0"), ("--num_keypoints", "positive")),
    (("stray",), ("unexpected arguments: stray",)),
])
def test_evaluate_py_command_line_errors_are_one_line(tmp_path, args, fragments):
  _one_error_line(_run("evaluate.py", *args, cwd=tmp_path), "evaluate.py", *fragments)


@pytest.mark.parametrize("args,fragments", [
    (("--config.batch_sise=8",), ("--config.batch_sise", "batch_size")),
    (("--frobnicate",), ("frobnicate",)),
    (("stray",), ("unexpected arguments: stray",)),
])
def test_train_py_command_line_and_config_errors_are_one_line(tmp_path, args, fragments):
  result = _run("train.py", "--config", REPO / "configs" / "smoke.py", *args, cwd=tmp_path)
  _one_error_line(result, "train.py", *fragments)


def test_train_py_missing_or_broken_config_file_is_one_line(tmp_path):
  _one_error_line(_run("train.py", "--config", tmp_path / "nope.py", cwd=tmp_path), "train.py",
                  "nope.py", "no such file")
  broken = tmp_path / "broken.py"
  broken.write_text("x = 1\n")  # no get_config()
  _one_error_line(_run("train.py", "--config", broken, cwd=tmp_path), "train.py", "get_config")


@pytest.mark.parametrize("args,fragments", [
    (("a.ply", "b.ply", "--num_keypoints", "0"), ("--num_keypoints 0", "positive")),
    (("a.ply", "b.ply", "--frobnicate"), ("--frobnicate",)),
    (("a.ply",), ("target",)),
    (("a.ply", "b.ply", "--scale", "0"), ("--scale 0", "positive")),
])
def test_register_command_line_errors_are_one_line(tmp_path, args, fragments):
  _one_error_line(_run("spinnet-register", *args, cwd=tmp_path), "spinnet-register", *fragments)


def test_train_py_help_lists_the_config_fields_with_defaults(tmp_path):
  result = _run("train.py", "--help", cwd=tmp_path)
  assert result.returncode == 0, result.stderr[-2000:]
  assert "--config.batch_size=76" in result.stdout  # the published default
  assert "--config.optim.learning_rate=" in result.stdout
  assert "--workdir" in result.stdout
  assert "All logic lives" not in result.stdout  # a developer's note, not help
  smoke = _run("train.py", "--help", "--config", REPO / "configs" / "smoke.py", cwd=tmp_path)
  assert "smoke.py" in smoke.stdout and "--config.batch_size=16" in smoke.stdout


@pytest.mark.parametrize("command", ["evaluate.py", "spinnet-register", "train.py"])
def test_help_is_written_for_users(tmp_path, command):
  result = _run(command, "--help", cwd=tmp_path)
  assert result.returncode == 0, result.stderr[-2000:]
  text = result.stdout
  for developer_words in ("what every entry point shares", "All logic lives", "pylint",
                          "quiet_startup_noise", "this file only parses"):
    assert developer_words not in text
  assert "exit status" in text.lower()
  if command != "train.py":
    assert "--scale" in text


def test_logs_are_plain_time_level_message_lines(tmp_path, weights_home):
  # A run that logs at INFO (the protocol) and then stops on a bad --scale.
  for verbose in (False, True):
    result = _run("evaluate.py", "--max_pairs", "1", "--scale", "-1", "--nocache",
                  *(["--verbose"] if verbose else []), cwd=tmp_path, home=weights_home)
    assert result.returncode == 2, result.stderr[-3000:]
    lines = result.stderr.splitlines()
    assert any("Synthetic benchmark" in line for line in lines), result.stderr[-3000:]
    info = [line for line in lines if "Synthetic benchmark" in line][0]
    if verbose:
      assert ABSL_LINE.match(info), info
    else:
      assert PLAIN_LINE.match(info) and not any(ABSL_LINE.match(line) for line in lines), info


def test_train_py_logs_plain_lines(tmp_path):
  # The 3DMatch config without its data: the start-up line, then one error line.
  result = _run("train.py", "--config", REPO / "configs" / "3dmatch.py", "--workdir",
                tmp_path / "run", cwd=tmp_path)
  assert result.returncode == 2
  lines = result.stderr.splitlines()
  assert not any(ABSL_LINE.match(line) for line in lines), result.stderr[-3000:]
  assert any(PLAIN_LINE.match(line) for line in lines), result.stderr[-3000:]


def test_the_library_never_sets_log_formats():
  # Only entry points call plain_log_lines (the commands in spinnet_jax/cli/ and the main() of
  # `python -m spinnet_jax.selfcheck`); the library modules never do.
  entry_points = {"cli/common.py", "cli/register.py", "cli/describe.py", "selfcheck.py"}
  package = REPO / "spinnet_jax"
  users = [p.relative_to(package).as_posix() for p in package.rglob("*.py")
           if "plain_log_lines(" in p.read_text()
           and p.relative_to(package).as_posix() not in entry_points]
  assert users == []


def test_unscale_transform_returns_the_files_units():
  truth = np.eye(4)
  truth[:3, 3] = [1200.0, -300.0, 50.0]  # millimetres
  scaled = truth.copy()
  scaled[:3, 3] *= 0.001
  np.testing.assert_allclose(cli.unscale_transform(scaled, 0.001), truth)


def test_scaled_dataset_scales_points_truth_and_the_rmse():
  from spinnet_jax.datasets.base import ScaledDataset  # pylint: disable=g-import-not-at-top
  from spinnet_jax.evaluation import runner  # pylint: disable=g-import-not-at-top
  base = runner.make_dataset("synthetic", seed=0)
  scaled = ScaledDataset(base, 1000.0)  # metres -> millimetres
  key = base.pairs[0].source_key
  np.testing.assert_allclose(scaled.load_points(key), base.load_points(key) * 1000, rtol=1e-6)
  pair, big = base.pairs[0], scaled.pairs[0]
  np.testing.assert_allclose(big.transform[:3, :3], pair.transform[:3, :3])
  np.testing.assert_allclose(big.transform[:3, 3], pair.transform[:3, 3] * 1000)
  info = metrics.information_matrix(base.load_points(key)[:500].astype(np.float64))
  rotation = np.eye(4)
  rotation[:2, :2] = [[np.cos(0.05), -np.sin(0.05)], [np.sin(0.05), np.cos(0.05)]]
  estimate = pair.transform @ rotation
  estimate[:3, 3] += [0.02, 0.0, -0.01]
  big_estimate = estimate.copy()
  big_estimate[:3, 3] *= 1000
  blocks = np.diag([1.0, 1.0, 1.0, 1000, 1000, 1000])
  small = metrics.registration_rmse(estimate, pair.transform, info)
  large = metrics.registration_rmse(big_estimate, big.transform, blocks @ info @ blocks)
  assert large == pytest.approx(1000 * small, rel=1e-6)
  with pytest.raises(ValueError, match="positive factor"):
    ScaledDataset(base, 0.0)


def test_results_and_runs_are_ignored():
  ignore = REPO / ".gitignore"
  if not ignore.exists():
    pytest.skip("not a git checkout")
  lines = {line.strip() for line in ignore.read_text().splitlines()}
  assert {"results/", "runs/"} <= lines


def test_readme_shows_reading_a_file():
  readme = REPO / "README.md"
  if not readme.exists():
    pytest.skip("no README beside the package")
  assert "spinnet_jax.io.read_point_cloud(" in readme.read_text()


@pytest.mark.slow
def test_describe_then_register_from_the_files_gives_registering_directly(tmp_path, shared_dir,
                                                                          weights_home):
  """spinnet-describe, then spinnet-register --descriptors: the transform spinnet-register gives
  alone (one seed per cloud on both routes), printed digit for digit. 64 keypoints a cloud
  (measured: likely correct, 23 mutual matches; at 32, SC2's inliers lie along a line), eight
  network batches of 8 where 100 took 13 (in the suite, idle, 2-core AVX2 EPYC: 61 s, 79 s at
  100)."""
  folder = shared_dir / "data" / "3dmatch" / "fragments_2p5cm" / "7-scenes-redkitchen"
  clouds = [folder / "cloud_bin_1.npz", folder / "cloud_bin_0.npz"]
  described = _run("spinnet-describe", *clouds, "--output_dir", tmp_path / "desc", "--keypoints",
                   "random:64", "--seed", "2", home=weights_home)
  assert described.returncode == 0, described.stderr[-3000:]
  direct = _run("spinnet-register", *clouds, "--keypoints", "random:64", "--seed", "2", "--out",
                tmp_path / "direct.txt", home=weights_home)
  stored = _run("spinnet-register", *clouds, "--descriptors", tmp_path / "desc", "--seed", "2",
                "--out", tmp_path / "stored.txt", home=weights_home)
  assert direct.returncode in (0, 3) and stored.returncode == direct.returncode, (
      direct.stderr[-2000:], stored.stderr[-2000:])
  assert (tmp_path / "stored.txt").read_text() == (tmp_path / "direct.txt").read_text()
