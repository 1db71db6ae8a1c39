"""Point cloud reading: every supported format round-trips, and bad files fail with clear errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from spinnet_jax import io

import helpers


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


def test_predator_pth(tmp_path, points):
  helpers.legacy_torch_save(tmp_path / "cloud_bin_0.pth", points)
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


# ----------------------------------------------------------------------------------------------
# Truncated or lying files: open3d returns the declared number of rows (the missing ones as
# zeros, or garbage) with only a printed warning, so the header is checked against the file.


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_truncated_binary_cloud_is_an_error(tmp_path, points, suffix):
  path = io.write_point_cloud(tmp_path / f"cloud{suffix}", points)
  data = path.read_bytes()
  path.write_bytes(data[:len(data) // 2])
  with pytest.raises(io.PointCloudError, match=rf"{path} is truncated.*declares 200 points.*"
                     "Copy or export the file again"):
    io.read_point_cloud(path)


def test_header_declaring_more_vertices_than_the_file_holds(tmp_path):
  path = tmp_path / "lying.ply"
  header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 100000\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n")
  path.write_bytes(header + np.random.default_rng(0).bytes(1000))
  with pytest.raises(io.PointCloudError, match=r"declares 100000 points, which need 1200000 "
                     r"bytes of data, but the file holds 1000"):
    io.read_point_cloud(path)


def test_truncated_ascii_ply_is_an_error(tmp_path, points):
  path = tmp_path / "cloud.ply"
  rows = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in points[:150])
  path.write_text("ply\nformat ascii 1.0\nelement vertex 200\nproperty double x\n"
                  f"property double y\nproperty double z\nend_header\n{rows}\n")
  with pytest.raises(io.PointCloudError, match=r"declares 200 points, which need 200 lines.*"
                     "holds 150"):
    io.read_point_cloud(path)


def test_real_fragment_cut_in_half(shared_dir, tmp_path):
  original = shared_dir / "data/3dmatch/fullres/7-scenes-redkitchen/cloud_bin_0.ply"
  cut = tmp_path / "cloud_bin_0.ply"
  data = original.read_bytes()
  cut.write_bytes(data[:len(data) // 2])
  with pytest.raises(io.PointCloudError, match=rf"{cut} is truncated.*258342 points"):
    io.read_point_cloud(cut)


@pytest.mark.parametrize("layout", ["float64 x 4", "float32 x 3"])
def test_kitti_bin_of_another_layout_names_the_expected_one(tmp_path, layout):
  rng = np.random.default_rng(0)
  scan = np.column_stack([rng.uniform(-60, 60, (4000, 2)), rng.uniform(-3, 2, 4000),
                          rng.uniform(0, 1, 4000)])
  path = tmp_path / "000000.bin"
  if layout == "float64 x 4":
    scan.astype(np.float64).tofile(path)
  else:
    scan[:, :3].astype(np.float32).tofile(path)  # 4000 x 12 bytes: a multiple of 16
  with pytest.raises(io.PointCloudError, match=r"implausible for a KITTI Velodyne \.bin, which "
                     r"holds N x 4 little-endian float32.*float64, or N x 3"):
    io.read_point_cloud(path)


# --- LAS/LAZ, through the optional laspy extra ---

_WKT_FEET = (
    'COMPD_CS["NAD83 / Ohio North (ft) + NAVD88 height (ft)",PROJCS["NAD83 / Ohio North (ft)",'
    'GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,'
    '298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
    'PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["false_easting",1968500],'
    'UNIT["foot",0.3048],AXIS["X",EAST],AXIS["Y",NORTH]],VERT_CS["NAVD88 height (ft)",'
    'VERT_DATUM["North American Vertical Datum 1988",2005],UNIT["foot",0.3048],'
    'AXIS["Up",UP]]]')
_WKT2_METRES = (
    'PROJCRS["ETRS89 / UTM zone 32N",BASEGEOGCRS["ETRS89",DATUM["European Terrestrial Reference '
    'System 1989",ELLIPSOID["GRS 1980",6378137,298.257222101,LENGTHUNIT["metre",1]]],'
    'PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199433]]],CONVERSION["UTM zone 32N",'
    'METHOD["Transverse Mercator"],PARAMETER["False easting",500000,LENGTHUNIT["metre",1]]],'
    'CS[Cartesian,2],AXIS["easting (E)",east,ORDER[1],LENGTHUNIT["metre",1]],'
    'AXIS["northing (N)",north,ORDER[2],LENGTHUNIT["metre",1]],ID["EPSG",25832]]')
_WKT_MIXED = _WKT_FEET.replace('VERT_CS["NAVD88 height (ft)",VERT_DATUM["North American '
                               'Vertical Datum 1988",2005],UNIT["foot",0.3048]',
                               'VERT_CS["NAVD88 height",VERT_DATUM["North American Vertical '
                               'Datum 1988",2005],UNIT["metre",1]')
_WKT_GEOGRAPHIC = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],'
                   'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]]')


@pytest.fixture
def laspy():
  return pytest.importorskip("laspy", reason="LAS/LAZ tests need the optional laspy extra "
                                             "(pip install 'spinnet-jax[las]')")


def _write_las(laspy, path, points, wkt=None, geokeys=None):
  header = laspy.LasHeader(point_format=6 if wkt else 3, version="1.4" if wkt else "1.2")
  header.scales, header.offsets = [0.01, 0.01, 0.001], [700000.0, 300000.0, 0.0]
  if wkt:
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
  if geokeys:
    directory = laspy.vlrs.known.GeoKeyDirectoryVlr()
    directory.geo_keys = []
    for key, value in geokeys.items():
      entry = laspy.vlrs.known.GeoKeyEntryStruct()
      entry.id, entry.tiff_tag_location, entry.count, entry.value_offset = key, 0, 1, value
      directory.geo_keys.append(entry)
    directory.geo_keys_header.number_of_keys = len(directory.geo_keys)
    header.vlrs.append(directory)
  las = laspy.LasData(header)
  las.x, las.y, las.z = points.T
  las.write(path)
  return path


def test_las_and_laz_are_read_with_the_headers_scale_and_offset(tmp_path, laspy):
  assert {".las", ".laz"} <= set(io.SUPPORTED_SUFFIXES)
  # Feet of a State Plane system: large coordinates stored as integers times 0.01 plus offsets.
  points = np.array([[700123.45, 300678.91, 812.345], [700500.0, 301000.25, 799.0],
                     [701999.99, 302000.01, 805.5]])
  for suffix in (".las", ".laz"):
    path = _write_las(laspy, tmp_path / f"tile{suffix}", points, _WKT_FEET)
    read = io.read_point_cloud(path)
    assert read.dtype == np.float64 and read.shape == (3, 3)
    np.testing.assert_allclose(read, points, rtol=0, atol=1e-9)
  (tmp_path / "broken.las").write_bytes(b"not a las file" * 20)
  with pytest.raises(io.PointCloudError, match="not a readable LAS/LAZ file"):
    io.read_point_cloud(tmp_path / "broken.las")


def test_a_las_without_laspy_names_the_extra(tmp_path, monkeypatch):
  (tmp_path / "tile.las").write_bytes(b"LASF" + b"\0" * 400)
  monkeypatch.setitem(__import__("sys").modules, "laspy", None)  # as if not installed
  for call in (io.read_point_cloud, io.read_file_unit):
    with pytest.raises(io.PointCloudError, match=r'pip install "spinnet-jax\[las\]"'):
      call(tmp_path / "tile.las")
  (tmp_path / "scan.e57").write_bytes(b"x")
  with pytest.raises(io.PointCloudError, match="supported: .*\\.las, \\.laz"):
    io.read_point_cloud(tmp_path / "scan.e57")


def test_a_laz_without_a_decompressor_names_the_extra(tmp_path, laspy, monkeypatch):
  path = _write_las(laspy, tmp_path / "tile.laz", np.zeros((2, 3)) + [7e5, 3e5, 0], _WKT_FEET)
  monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
  with pytest.raises(io.PointCloudError, match=r"lazrs.*pip install \"spinnet-jax\[las\]\""):
    io.read_point_cloud(path)


@pytest.mark.parametrize("wkt,geokeys,expected", [
    (_WKT_FEET, None, ("ft", 0.3048, "WKT CRS record 'NAD83 / Ohio North (ft) + NAVD88")),
    (_WKT2_METRES, None, ("m", 1.0, "ETRS89 / UTM zone 32N")),
    (None, {1024: 1, 3072: 2236, 3076: 9003, 4099: 9003},
     ("us-ft", 1200 / 3937, "GeoTIFF ProjLinearUnitsGeoKey (9003)")),
    (None, {1024: 1, 3072: 2236}, None),  # the EPSG code's unit: only pyproj knows it
    (_WKT_MIXED, None, None),  # feet across, metres up: no one factor
    (_WKT_GEOGRAPHIC, None, None),  # degrees
    (None, None, None),  # no CRS
])
def test_the_unit_a_las_header_names(tmp_path, laspy, wkt, geokeys, expected):
  path = _write_las(laspy, tmp_path / "tile.las", np.zeros((2, 3)) + [7e5, 3e5, 0], wkt, geokeys)
  unit = io.read_file_unit(path)
  if expected is None:
    assert unit is None, unit
  else:
    assert (unit.name, unit.metres) == expected[:2] and expected[2] in unit.source, unit
  assert io.read_file_unit(tmp_path / "other.ply") is None  # other formats carry no unit


def test_the_unit_of_a_crs_pyproj_parsed():
  """With pyproj installed laspy hands over a CRS: its axes' units decide (a stand-in here)."""
  from types import SimpleNamespace  # pylint: disable=g-import-not-at-top
  axis = lambda name, factor: SimpleNamespace(unit_name=name, unit_conversion_factor=factor)
  header = lambda *axes: SimpleNamespace(vlrs=[], evlrs=[], parse_crs=lambda: SimpleNamespace(
      name="some CRS", axis_info=list(axes)))
  unit = io.las_header_unit(header(axis("US survey foot", 0.304800609601219),
                                   axis("US survey foot", 0.304800609601219)))
  assert (unit.name, unit.metres, unit.source) == ("us-ft", 1200 / 3937,
                                                   "its CRS 'some CRS' (pyproj)")
  assert io.las_header_unit(header(axis("degree", 0.0174532925199433),
                                   axis("degree", 0.0174532925199433), axis("metre", 1))) is None
  assert io.las_header_unit(header(axis("metre", 1.0), axis("foot", 0.3048))) is None
  clarke = io.las_header_unit(header(axis("Clarke's foot", 0.3047972654)))
  assert (clarke.name, clarke.metres) == ("Clarke's foot", 0.3047972654)
