"""User errors are the project's own types; an internal ValueError is a bug and
shows its traceback."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import spinnet_jax
from spinnet_jax.weights import integrity, torch_checkpoint
from spinnet_jax.descriptor import checkpoints
from spinnet_jax import errors, io
from spinnet_jax.cli import common as cli


def test_the_file_format_errors_are_user_errors_and_still_value_errors():
  for kind in (io.PointCloudError, torch_checkpoint.CheckpointFormatError,
               checkpoints.ConfigMismatchError, integrity.CheckpointIntegrityError,
               errors.ShapeError, errors.ScaleError, errors.OptionError):
    assert issubclass(kind, spinnet_jax.SpinNetInputError) and issubclass(kind, ValueError), kind
  caught = cli.user_errors()
  assert spinnet_jax.SpinNetInputError in caught and FileNotFoundError in caught
  assert ValueError not in caught and not issubclass(ValueError, caught)


def test_input_checks_raise_the_project_types():
  with pytest.raises(errors.ShapeError, match="shape \\(N, 3\\)"):
    spinnet_jax.describe(np.zeros((10, 4)), np.zeros((1, 3)))
  with pytest.raises(errors.OptionError, match="batch_size"):
    spinnet_jax.make_describe_fn("3dmatch", batch_size=0)
  with pytest.raises(spinnet_jax.SpinNetInputError, match="Unknown preset"):
    spinnet_jax.get_preset("nope")


_REGISTER = textwrap.dedent("""
    import sys
    import numpy as np
    from spinnet_jax.descriptor import network
    from spinnet_jax.cli import register as cli
    {patch}
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-1.0, 1.0, (400, 3)) * [1.0, 1.0, 0.05] + [0.0, 0.0, 2.0]
    np.save(sys.argv[1], cloud)
    sys.exit(cli.main([sys.argv[1], sys.argv[1], "--keypoints", "random:8", "--no-icp"]))
""")


def _register(tmp_path, patch: str) -> subprocess.CompletedProcess:
  return subprocess.run([sys.executable, "-c", _REGISTER.format(patch=patch),
                         str(tmp_path / "cloud.npy")], capture_output=True, text=True,
                        timeout=900)


def test_an_internal_value_error_shows_a_traceback_not_a_user_error(tmp_path, weights_home):
  del weights_home
  result = _register(tmp_path, textwrap.dedent("""
      def broken(self, *args, **kwargs):
        raise ValueError("internal: a bug inside the network")
      network.SpinNet.from_coordinates = broken
  """))
  assert result.returncode == 1, result.stderr[-3000:]
  assert "Traceback" in result.stderr and "internal: a bug inside the network" in result.stderr
  assert "spinnet-register: error:" not in result.stderr


def test_a_user_error_from_inside_still_reads_as_one(tmp_path, weights_home):
  del weights_home
  result = _register(tmp_path, textwrap.dedent("""
      from spinnet_jax import errors
      def refused(self, *args, **kwargs):
        raise errors.SpinNetInputError("refused: bad input found deep inside")
      network.SpinNet.from_coordinates = refused
  """))
  assert result.returncode == 2, result.stderr[-3000:]
  assert "spinnet-register: error: refused: bad input found deep inside" in result.stderr
  assert "Traceback" not in result.stderr


def test_lonely_keypoints_drawn_from_the_cloud_are_not_called_off_the_cloud(caplog):
  """Issue 34, 7: "no neighbour within 2 ... Check that the keypoints lie on the cloud" was
  printed for isolated points the package had drawn from the cloud itself. A keypoint that is a
  point of the cloud counts itself (count 1); one off the cloud counts nothing (count 0)."""
  import logging  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import input_checks, presets  # pylint: disable=g-import-not-at-top
  from helpers import surface_cloud  # pylint: disable=g-import-not-at-top
  cloud = surface_cloud(np.random.default_rng(0), 3000, 0.5)
  preset = presets.get_preset("3dmatch")
  with caplog.at_level(logging.WARNING):
    input_checks.check_scale(cloud, np.array([1, 1, 900, 1200]), preset)
  text = caplog.text
  assert "2 of 4 keypoints have no neighbour within 0.3 but themselves" in text, text
  assert "uninformative and rarely match" in text
  assert "lie on the cloud" not in text
  caplog.clear()
  with caplog.at_level(logging.WARNING):
    input_checks.check_scale(cloud, np.array([0, 900, 1200]), preset)
  assert "1 of 3 keypoints have no neighbour within 0.3" in caplog.text
  assert "Check that the keypoints lie on the cloud" in caplog.text
