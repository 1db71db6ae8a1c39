"""Units on the command line (issue 34): --units and --scale convert every coordinate the user
gives, a LAS header's unit is read, and everything printed and written is in the files' units.

spinnet-register runs in this process with the model and the registration replaced by stand-ins
(no network), so these tests read what the command passes on and what it prints.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from spinnet_jax.cli import describe as describe_cli
from spinnet_jax.cli import register as cli
from spinnet_jax import keypoints as keypoints_lib
from spinnet_jax.descriptor.presets import get_preset
from spinnet_jax.registration import clouds as clouds_lib
from spinnet_jax.registration import pipeline
from spinnet_jax.registration.result import Registration, Verdict
from spinnet_jax.storage import describe_many
from helpers import rotation_z

FOOT = 0.3048


class _Loaded:
  preset = get_preset("3dmatch")
  source = "stand-in"


def _registration(transform_m: np.ndarray, rmse_m: float = 0.0075) -> Registration:
  """A registration as the pipeline returns it: in the metres it registered in."""
  figures = {"num_inliers": 3, "num_matches": 4, "fitness": 0.6, "overlap": 0.5}
  kp = np.arange(12, dtype=np.float64).reshape(4, 3)
  return Registration(transform_m, 0.6, rmse_m, 4, transform_m, 0.2, kp, kp + 1.0,
                      Verdict(0.9, True, 15.0, 0.3, figures), np.array([[0, 0], [1, 1]]),
                      {"match": 0.1})


@pytest.fixture
def command(monkeypatch):
  """Runs spinnet-register in this process; returns what reached `pipeline.register`."""
  seen = {}

  def register(source, target, **kwargs):
    seen.update(source=source, target=target, **kwargs)
    return seen.get("result") or _registration(np.eye(4))

  monkeypatch.setattr(cli, "_load_model", lambda args: _Loaded())
  monkeypatch.setattr(cli, "plain_log_lines", lambda verbose: None)  # process-wide set-up
  monkeypatch.setattr(cli, "quiet_startup_noise", lambda: None)
  monkeypatch.setattr(pipeline, "register", register)

  def run(*args):
    seen["status"] = cli.main([str(a) for a in args])
    return seen

  run.seen = seen  # a test sets seen["result"]: what the stand-in registration returns
  return run


def _surface(rng, num=4000, size=2.0):
  uv = rng.uniform(0, size, (num, 2))
  return np.c_[uv, 0.1 * np.sin(3 * uv[:, 0]) + 2.0]


def test_scale_converts_keypoint_files_of_coordinates(tmp_path, command):
  """Issue 34, 1: --scale 0.001 scaled the clouds but not a keypoint file of x y z rows."""
  rng = np.random.default_rng(0)
  cloud_m = _surface(rng)
  np.save(tmp_path / "a.npy", cloud_m * 1000)  # millimetres
  np.save(tmp_path / "b.npy", cloud_m * 1000)
  np.savetxt(tmp_path / "kp_a.txt", cloud_m[:5] * 1000)  # coordinates, millimetres
  np.savetxt(tmp_path / "kp_b.txt", np.arange(5), fmt="%d")  # indices
  seen = command(tmp_path / "a.npy", tmp_path / "b.npy", "--scale", 0.001, "--keypoints",
                 f"{tmp_path / 'kp_a.txt'},{tmp_path / 'kp_b.txt'}")
  kp_source, kp_target = clouds_lib.keypoint_pair(seen["keypoints"], seen["source"],
                                                  seen["target"], 0)
  np.testing.assert_allclose(kp_source, cloud_m[:5], rtol=1e-9, atol=1e-9)  # metres
  np.testing.assert_allclose(kp_target, cloud_m[:5], rtol=1e-9, atol=1e-9)
  assert "keypoint files of coordinates" in " ".join(cli._parser().format_help().split())


def test_units_name_the_factor_and_refuse_scale_beside_them(tmp_path, command, capsys):
  rng = np.random.default_rng(1)
  cloud_ft = _surface(rng) / FOOT
  np.save(tmp_path / "a.npy", cloud_ft)
  for units, factor in (("ft", FOOT), ("us-ft", 1200 / 3937), ("mm", 0.001), ("m", 1.0)):
    seen = command(tmp_path / "a.npy", tmp_path / "a.npy", "--units", units, "--sensor", "1,2,3")
    np.testing.assert_allclose(seen["source"], cloud_ft * factor, rtol=1e-12)
    np.testing.assert_allclose(seen["sensor"][0], np.array([1, 2, 3]) * factor, rtol=1e-12)
  with pytest.raises(SystemExit) as stop:
    cli.main([str(tmp_path / "a.npy")] * 2 + ["--units", "ft", "--scale", "0.3048"])
  assert stop.value.code == 2
  err = capsys.readouterr().err
  assert "--scale" in err and "--units" in err and "not allowed" in err
  help_text = " ".join(cli._parser().format_help().split())
  assert "us-ft (US survey foot, 1200/3937 m)" in help_text and "0.3048 m" in help_text


def test_the_outputs_are_in_the_files_units_and_say_which(tmp_path, command, capsys,
                                                          monkeypatch):
  """Issue 34, 5: the plot's axes said (m) for feet; the printed RMSE was in metres ("scaled
  units") where the --table file had feet."""
  rng = np.random.default_rng(2)
  cloud_ft = _surface(rng) / FOOT
  np.save(tmp_path / "a.npy", cloud_ft)
  labels = []
  monkeypatch.setattr("matplotlib.figure.Figure.savefig", lambda fig, path, **k: labels.extend(
      [ax.get_xlabel() for ax in fig.axes] + [ax.get_ylabel() for ax in fig.axes]))
  shift_m = np.eye(4)
  shift_m[:3, 3] = [0.3048, 0.0, 0.0]  # one foot
  command.seen["result"] = _registration(shift_m, rmse_m=0.0075)
  for units, label in (("--scale", "file units"), ("--units", "ft")):
    seen = command(tmp_path / "a.npy", tmp_path / "a.npy", units,
                   "ft" if units == "--units" else FOOT, "--table", tmp_path / "t.json", "--plot",
                   tmp_path / "p.png", "--correspondences", tmp_path / "m.csv")
    assert seen["status"] == 0
    out = capsys.readouterr().out
    rmse = 0.0075 / FOOT
    assert f"inlier RMSE {rmse:.4f} {label}" in out, out
    assert f"translation in {label}" in out and f"coordinates in {label}" in out
    row = json.loads((tmp_path / "t.json").read_text())[0]
    assert row["inlier_rmse"] == pytest.approx(rmse) and row["units"] == label
    assert row["transform"][3] == pytest.approx(1.0)  # one foot
    assert labels and all(text.endswith(f"({label})") for text in labels), labels
    labels.clear()


def test_ground_truth_rte_is_measured_at_the_source_centroid(tmp_path, command, capsys):
  """Issue 34, 6: RTE 143.73 cm for points 0.04 cm from the truth: the translation columns of
  two transforms of clouds 8e5 ft from the origin differ by the rotation error times 8e5 ft."""
  rng = np.random.default_rng(3)
  cloud_ft = _surface(rng, size=300 / FOOT) + [8e5, 6e5, 100.0]  # a tile far from its origin
  np.save(tmp_path / "a.npy", cloud_ft)
  truth = np.eye(4)
  truth[:3, :3] = rotation_z(0.3)
  truth[:3, 3] = [120.0, -40.0, 2.0]  # feet
  # The centroid of the source as registration reads it: voxel-downsampled at R / 12.
  centre = keypoints_lib.voxel_downsample(cloud_ft * FOOT, 0.3 / 12).mean(axis=0) / FOOT
  # The estimate: the truth, then 0.001 deg more about the centroid and 0.0013 ft off there.
  spin = np.eye(4)
  spin[:3, :3] = rotation_z(np.radians(0.001))
  spin[:3, 3] = centre - spin[:3, :3] @ centre + [0.0013, 0.0, 0.0]
  estimate_ft = truth @ spin
  np.savetxt(tmp_path / "truth.txt", truth)
  estimate_m = estimate_ft.copy()
  estimate_m[:3, 3] *= FOOT  # what the pipeline returns: metres
  command.seen["result"] = _registration(estimate_m)
  for units, label in (("--scale", "file units"), ("--units", "ft")):
    assert command(tmp_path / "a.npy", tmp_path / "a.npy", units,
                   FOOT if units == "--scale" else "ft", "--ground_truth",
                   tmp_path / "truth.txt")["status"] == 0
    line = [l for l in capsys.readouterr().out.splitlines() if l.startswith("RRE")][0]
    assert f"RTE 0.0013 {label} (0.04 cm; at the source cloud's centroid)" in line, line
    assert "RRE 0.001 deg" in line
  assert "centroid" in " ".join(cli._parser().format_help().split())


@pytest.fixture
def laspy():
  return pytest.importorskip("laspy", reason="LAS/LAZ tests need the optional laspy extra "
                                             "(pip install 'spinnet-jax[las]')")


_WKT_US_FEET = (
    'PROJCS["NAD83(2011) / Florida East (ftUS)",GEOGCS["NAD83(2011)",DATUM["NAD83_2011",'
    'SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],'
    'UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
    'PARAMETER["false_easting",656166.667],UNIT["US survey foot",0.304800609601219],'
    'AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG","6438"]]')


def _write_las(laspy, path, points, wkt=None):
  header = laspy.LasHeader(point_format=6, version="1.4")
  header.scales, header.offsets = [0.001] * 3, points.min(axis=0)
  if wkt:
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
  las = laspy.LasData(header)
  las.x, las.y, las.z = points.T
  las.write(path)
  return path


def test_a_las_header_unit_is_used_and_logged(tmp_path, command, laspy, caplog):
  """Issue 34, 2: a LAS/LAZ header's CRS unit converts the clouds when no --units/--scale."""
  rng = np.random.default_rng(4)
  cloud_ft = np.round(_surface(rng) / FOOT + [8e5, 6e5, 0.0], 3)
  _write_las(laspy, tmp_path / "a.las", cloud_ft, _WKT_US_FEET)
  np.save(tmp_path / "b.npy", cloud_ft)  # no unit of its own: taken to be the header's
  with caplog.at_level(logging.INFO):
    seen = command(tmp_path / "a.las", tmp_path / "b.npy")
  np.testing.assert_allclose(seen["source"], cloud_ft * 1200 / 3937, rtol=1e-12)
  np.testing.assert_allclose(seen["target"], cloud_ft * 1200 / 3937, rtol=1e-12)
  assert "US survey feet (us-ft), read from its WKT CRS record" in caplog.text
  assert "b.npy carries no unit: taken to be in us-ft too" in caplog.text
  seen = command(tmp_path / "a.las", tmp_path / "b.npy", "--units", "m")  # --units overrides
  np.testing.assert_allclose(seen["source"], cloud_ft, rtol=1e-12)


def test_spinnet_describe_takes_units_and_its_files_record_the_scale(tmp_path, monkeypatch):
  """Issue 34, 2: spinnet-describe had no --units/--scale; its files say what was applied."""
  rng = np.random.default_rng(5)
  cloud_m = _surface(rng, 600)
  np.save(tmp_path / "a.npy", cloud_m / FOOT)
  np.savetxt(tmp_path / "kp.txt", cloud_m[:4] / FOOT)  # coordinates in feet
  described = []

  class Model:
    source, preset = "stand-in", get_preset("3dmatch")

  from spinnet_jax import api  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  monkeypatch.setattr(model_lib, "load_pretrained", lambda model: Model())
  monkeypatch.setattr(api, "describe", lambda points, kp, **k: described.append(
      (points, kp)) or np.ones((len(kp), 32), np.float32))
  monkeypatch.setattr(describe_cli.cli, "quiet_startup_noise", lambda: None)
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  monkeypatch.setattr(spinnet_jax, "enable_persistent_cache", lambda: None)
  for spec, first in (("random:5", None), (str(tmp_path / "kp.txt"), cloud_m[:4])):
    out = tmp_path / ("desc" if first is None else "desc_kp")
    assert describe_cli.main([str(tmp_path / "a.npy"), "--output_dir", str(out), "--units", "ft",
                              "--keypoints", spec]) == 0
    points, kp = described.pop()
    np.testing.assert_allclose(points, cloud_m, rtol=1e-12)  # metres
    if first is not None:
      np.testing.assert_allclose(kp, first, rtol=1e-9)
    stored = describe_many.read_descriptors(out / "a.npz")
    assert float(stored["scale"]) == FOOT and stored["units"] == "ft"
    np.testing.assert_allclose(stored["keypoints"], kp)
  assert describe_many.recorded_scale(tmp_path / "desc" / "a.npz") == FOOT
  # The same folder read by a registration without the unit: refused, not misread.
  with pytest.raises(ValueError, match="multiplied by 0.3048.*same --units or --scale"):
    cli._stored(type("Args", (), {"descriptors": str(tmp_path / "desc")}),
                [str(tmp_path / "a.npy")], 1.0)
  assert cli._stored(type("Args", (), {"descriptors": str(tmp_path / "desc")}),
                     [str(tmp_path / "a.npy")], FOOT)


def test_no_free_space_reaches_the_registration_of_one_pair(tmp_path, command):
  """Scans not in their sensors' frames: the verdict must not read a free-space share measured
  from a sensor that is not there, for one pair as for a scene."""
  np.save(tmp_path / "a.npy", _surface(np.random.default_rng(3)))
  assert command(tmp_path / "a.npy", tmp_path / "a.npy")["free_space"] is True
  assert command(tmp_path / "a.npy", tmp_path / "a.npy", "--no_free_space")["free_space"] is False
