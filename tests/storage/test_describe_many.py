"""`spinnet_jax.describe_files` and `spinnet-describe` in one process: outputs, resume, errors.

The 2-process run that must give the same folder is in tests/evaluation/test_distributed_evaluation.py.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

import spinnet_jax
from helpers import random_model, small_preset, surface_cloud
from spinnet_jax.storage import describe_many
from spinnet_jax import io
from spinnet_jax import keypoints as keypoints_lib
from spinnet_jax.cli import describe as describe_cli


@pytest.fixture(scope="module")
def model():
  return random_model(small_preset(points_per_patch=128))


@pytest.fixture
def clouds(tmp_path) -> pathlib.Path:
  rng = np.random.default_rng(0)
  folder = tmp_path / "clouds"
  (folder / "b").mkdir(parents=True)
  np.save(folder / "scan_0.npy", surface_cloud(rng, 3000, 1.0))
  np.savez(folder / "scan_1.npz", points=surface_cloud(rng, 2500, 1.0))
  np.save(folder / "b" / "scan_0.npy", surface_cloud(rng, 2000, 1.0))  # the same stem
  return folder


def _describe(inputs, out, model, **kw):
  return spinnet_jax.describe_files(inputs, out, keypoints="random:6", model=model, **kw)


def test_one_file_per_cloud_equal_to_describe_and_a_rerun_skips(clouds, tmp_path, model):
  out = tmp_path / "out"
  result = _describe([str(clouds / "*.np*"), str(clouds / "b" / "scan_0.npy")], out, model)
  names = sorted(p.name for p in out.glob("*.npz"))
  # Stems that repeat get the folder above them; a unique one stays as it is.
  assert names == ["b-scan_0.npz", "clouds-scan_0.npz", "scan_1.npz"], names
  assert len(result.written) == 3 and not result.skipped and result.share == result.total == 3
  stored = describe_many.read_descriptors(out / "scan_1.npz")
  points = io.read_point_cloud(clouds / "scan_1.npz")
  # Patches drawn with the cloud's own seed, as `register` draws them.
  expected = spinnet_jax.describe(points, stored["keypoints"], model=model,
                                  seed=keypoints_lib.cloud_seed(0, points))
  np.testing.assert_array_equal(stored["descriptors"], expected)
  assert stored["keypoints"].shape == (6, 3) and stored["preset"] == model.preset.name
  assert stored["seed"] == 0 and isinstance(stored["seed"], int)  # a number, not "0"
  assert (stored["precision"], stored["keypoint_spec"]) == ("float32", "random:6")
  # Written as any file the user writes (the umask's mode), not mkstemp's 0600.
  import os  # pylint: disable=g-import-not-at-top
  umask = os.umask(0o022)
  os.umask(umask)
  assert (out / "scan_1.npz").stat().st_mode & 0o777 == 0o666 & ~umask
  assert stored["spinnet_jax_version"] == spinnet_jax.__version__
  assert stored["model"] == model.source and stored["source"].endswith("scan_1.npz")

  again = _describe([str(clouds / "*.np*"), str(clouds / "b" / "scan_0.npy")], out, model)
  assert not again.written and len(again.skipped) == 3


@pytest.mark.parametrize("damage", ["truncate", "descriptors", "nan", "seed", "version"])
def test_a_damaged_or_different_output_is_described_again(clouds, tmp_path, model, damage,
                                                          caplog):
  out = tmp_path / "out"
  _describe([clouds / "scan_1.npz"], out, model)
  path = out / "scan_1.npz"
  good = describe_many.read_descriptors(path)
  if damage == "truncate":  # a file cut short (a copy that died, a full disk)
    path.write_bytes(path.read_bytes()[:200])
  elif damage in ("descriptors", "nan"):  # the arrays changed behind the checksum
    fields = dict(good)
    fields["descriptors"] = good["descriptors"] * (np.nan if damage == "nan" else 1.001)
    np.savez(path, **fields)
  elif damage == "version":  # a file an older release wrote
    np.savez(path, **dict(good, spinnet_jax_version="0.0.1"))
  seed = 1 if damage == "seed" else 0
  result = _describe([clouds / "scan_1.npz"], out, model, seed=seed)
  assert result.written == [path] and not result.skipped
  assert "describing it again" in caplog.text
  redone = describe_many.read_descriptors(path)
  if damage != "seed":
    np.testing.assert_array_equal(redone["descriptors"], good["descriptors"])
  assert redone["seed"] == seed


def test_a_larger_count_grows_the_file_by_the_new_keypoints_only(clouds, tmp_path, model,
                                                                 monkeypatch):
  out, source = tmp_path / "out", [clouds / "scan_1.npz"]
  spinnet_jax.describe_files(source, out, keypoints="random:6", model=model)
  small = describe_many.read_descriptors(out / "scan_1.npz")
  calls = []
  real = describe_many_api_describe = spinnet_jax.api.describe
  monkeypatch.setattr(spinnet_jax.api, "describe",
                      lambda p, k, **kw: calls.append(len(k)) or real(p, k, **kw))
  grown = spinnet_jax.describe_files(source, out, keypoints="random:10", model=model)
  assert calls == [4] and grown.described == 4 and grown.written == [out / "scan_1.npz"]
  large = describe_many.read_descriptors(out / "scan_1.npz")
  assert large["keypoint_spec"] == "random:10"
  np.testing.assert_array_equal(large["keypoints"][:6], small["keypoints"])
  np.testing.assert_array_equal(large["descriptors"][:6], small["descriptors"])
  # What describing 10 at once writes, row for row.
  monkeypatch.setattr(spinnet_jax.api, "describe", describe_many_api_describe)
  spinnet_jax.describe_files(source, tmp_path / "once", keypoints="random:10", model=model)
  once = describe_many.read_descriptors(tmp_path / "once" / "scan_1.npz")
  np.testing.assert_array_equal(large["descriptors"], once["descriptors"])
  # A smaller count of the same order is held by the file: nothing described, nothing written.
  monkeypatch.setattr(spinnet_jax.api, "describe", lambda *a, **k: pytest.fail("described"))
  kept = spinnet_jax.describe_files(source, out, keypoints="random:3", model=model)
  assert kept.skipped == [out / "scan_1.npz"] and not kept.written


def test_list_file_and_keypoint_template(clouds, tmp_path, model):
  listing = tmp_path / "clouds.txt"
  listing.write_text("# two of them\nclouds/scan_0.npy\n\nclouds/scan_1.npz\n")
  kp_dir = tmp_path / "kp"
  kp_dir.mkdir()
  for stem in ("scan_0", "scan_1"):
    np.savetxt(kp_dir / f"{stem}.txt", [0, 5, 7], fmt="%d")
  spinnet_jax.describe_files([listing], tmp_path / "out", keypoints=str(kp_dir / "{stem}.txt"),
                             model=model)
  stored = describe_many.read_descriptors(tmp_path / "out" / "scan_0.npz")
  np.testing.assert_array_equal(stored["keypoints"], np.load(clouds / "scan_0.npy")[[0, 5, 7]])


@pytest.mark.parametrize("argv, message", [
    (["nothing/*.ply"], "matches no file"),
    (["missing.ply"], "no such cloud file"),
    (["{clouds}"], "is a folder"),
    (["{clouds}/scan_0.npy", "--keypoints", "grid:5"], "neither a method nor an existing file"),
    ([], "nothing to describe"),
    (["{clouds}/scan_0.npy", "--coordinator_address", "127.0.0.1:1"], "--num_processes"),
])
def test_cli_user_errors_exit_2_with_one_line(clouds, tmp_path, capsys, argv, message):
  argv = [a.format(clouds=clouds) for a in argv] + ["--output_dir", str(tmp_path / "o")]
  assert describe_cli.main(argv) == 2
  err = capsys.readouterr().err
  assert "Traceback" not in err and message in err, err
  assert not (tmp_path / "o").exists() or not list((tmp_path / "o").iterdir())


def test_shards_of_independent_jobs_cover_every_cloud_once(clouds, tmp_path, model):
  inputs = [str(clouds / "*.np*")]
  done = [_describe(inputs, tmp_path / "out", model, shard=(i, 2)) for i in range(2)]
  assert [r.share for r in done] == [1, 1] and all(r.total == 2 for r in done)
  assert sorted(p.name for r in done for p in r.written) == ["scan_0.npz", "scan_1.npz"]
  with pytest.raises(ValueError, match="shard 2/2"):
    _describe(inputs, tmp_path / "out", model, shard=(2, 2))


def test_cli_summary_names_the_folder_once(tmp_path, capsys, monkeypatch):
  """`--output_dir desc/` is reported as desc/, not desc//."""
  monkeypatch.setattr(describe_cli.cli, "quiet_startup_noise", lambda: None)
  monkeypatch.setattr(spinnet_jax, "enable_persistent_cache", lambda: None)
  monkeypatch.setattr(describe_many, "describe_files", lambda *a, **k: describe_many.
                      DescribeFilesResult([], [], 0, 0, 0.0))
  monkeypatch.setattr(describe_cli, "_inputs", lambda args: [])
  folder = str(tmp_path / "desc") + "/"
  assert describe_cli.main(["x.ply", "--output_dir", folder]) == 0
  out = capsys.readouterr().out
  assert out.rstrip().endswith(f"-> {folder}") and "//" not in out.replace(str(tmp_path), ""), out


def test_one_default_keypoint_count_for_describing_and_registering():
  """spinnet-describe defaulted to random:5000 and spinnet-register to random:1000, so the
  describe-once route registered other keypoints than registering directly."""
  import inspect  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import pipeline  # pylint: disable=g-import-not-at-top
  default = pipeline.DEFAULT_KEYPOINTS
  parser = describe_cli._parser()  # pylint: disable=protected-access
  assert parser.get_default("keypoints") == default
  assert inspect.signature(spinnet_jax.describe_files).parameters["keypoints"].default == default
