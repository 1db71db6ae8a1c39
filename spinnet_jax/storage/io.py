"""Reading point clouds from the files people actually have.

One entry point, `read_point_cloud(path)`, turns every format the SpinNet ecosystem ships into an
(N, 3) float64 array in the file's own units: `.ply`/`.pcd` (and the other formats open3d reads),
`.npz` with a `points` array, `.npy`, Predator's `.pth` (a legacy torch pickle of one numpy array,
read here without torch through a restricted unpickler), KITTI Velodyne `.bin` (N x 4 float32) and
LAS/LAZ (`.las`/`.laz`, through the optional laspy extra: `pip install "spinnet-jax[las]"`).
`read_file_unit(path)` says which linear unit a LAS/LAZ header's coordinate reference system
names (`UNITS` lists the ones with a short name, such as `spinnet-register --units` takes).
Failures say what was wrong with which file: missing, empty, or not a point cloud at all. A
`.ply`/`.pcd` whose header declares more points than the file holds (a cut-off copy, which open3d
would fill with zeros) and a `.bin` whose records are implausible for KITTI's layout are errors.
Rigid transforms (4x4 text matrices, as `spinnet-register --out` writes them) live here too.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
import pickle
import re
from typing import Optional, Union

import numpy as np

from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]

_OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
_LAS_SUFFIXES = (".las", ".laz")
SUPPORTED_SUFFIXES = _OPEN3D_SUFFIXES + (".npz", ".npy", ".pth", ".bin") + _LAS_SUFFIXES
# What a user without the optional extra is told to run.
LAS_EXTRA_HINT = 'pip install "spinnet-jax[las]"'

# Linear units with a short name (`--units`): metres per unit. The international foot is exactly
# 0.3048 m; the US survey foot (many US State Plane systems) is 1200/3937 m, 2 ppm longer.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "ft": 0.3048, "us-ft": 1200 / 3937}
UNIT_NAMES = {"m": "metres", "cm": "centimetres", "mm": "millimetres", "ft": "feet",
              "us-ft": "US survey feet"}


class PointCloudError(InputError):
  """A file exists but holds no usable point cloud (empty, or in a format we cannot parse)."""


def read_point_cloud(path: PathLike) -> np.ndarray:
  """Reads a point cloud file into an (N, 3) float64 array.

  Non-finite points (NaN rows that organised depth-camera clouds carry) are dropped with a
  warning, so every returned point is finite.

  Args:
    path: a `.ply`, `.pcd` (or `.xyz`/`.pts`), `.npz` (array `points`, or its only array),
      `.npy`, Predator `.pth`, KITTI Velodyne `.bin` or `.las`/`.laz` file (LAS needs the
      optional extra, `pip install "spinnet-jax[las]"`; x, y, z with the header's scale and
      offset applied).

  Returns:
    (N, 3) float64 coordinates, N >= 1, in the file's own units (`read_file_unit` says which,
    where a LAS/LAZ header names them).

  Raises:
    FileNotFoundError: the file does not exist.
    PointCloudError: the file is empty, holds no points or is not a readable point cloud (or a
      .las/.laz without laspy installed).
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"Point cloud file not found: {path}")
  if path.is_dir():
    raise PointCloudError(f"{path} is a directory, not a point cloud file.")
  suffix = path.suffix.lower()
  if path.stat().st_size == 0:
    raise PointCloudError(f"{path} is an empty file (0 bytes): it holds no points.")
  if suffix in _OPEN3D_SUFFIXES:
    points = _read_with_open3d(path)
  elif suffix == ".npz":
    points = _read_npz(path)
  elif suffix == ".npy":
    points = _read_npy(path)
  elif suffix == ".pth":
    points = _read_predator_pth(path)
  elif suffix == ".bin":
    points = _read_kitti_bin(path)
  elif suffix in _LAS_SUFFIXES:
    points = _read_las(path)
  else:
    raise PointCloudError(f"{path}: unsupported point cloud format {suffix or '(no suffix)'!r}; "
                          f"supported: {', '.join(SUPPORTED_SUFFIXES)}.")
  return _checked_points(points, path)


def write_point_cloud(path: PathLike, points: np.ndarray) -> pathlib.Path:
  """Writes (N, 3) points as `.ply`/`.pcd` (via open3d), `.npz` (`points`) or `.npy`."""
  path = pathlib.Path(path)
  points = np.asarray(points, dtype=np.float64)
  if points.ndim != 2 or points.shape[1] != 3:
    raise InputError(f"points must have shape (N, 3), got {points.shape}.")
  path.parent.mkdir(parents=True, exist_ok=True)
  suffix = path.suffix.lower()
  if suffix == ".npz":
    np.savez(path, points=points.astype(np.float32))
  elif suffix == ".npy":
    np.save(path, points)
  elif suffix in (".ply", ".pcd"):
    import open3d as o3d  # pylint: disable=g-import-not-at-top
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if not o3d.io.write_point_cloud(str(path), cloud):
      raise OSError(f"open3d could not write {path}.")
  else:
    raise InputError(f"Cannot write {suffix!r}; use .ply, .pcd, .npz or .npy.")
  return path


def read_transform(path: PathLike) -> np.ndarray:
  """Reads a 4x4 rigid transform from a text file (4 rows of 4 numbers, or 16 numbers)."""
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"Transform file not found: {path}")
  values = np.loadtxt(path, dtype=np.float64, comments="#").reshape(-1)
  if values.size != 16:
    raise InputError(f"{path}: expected 16 numbers (a 4x4 matrix), found {values.size}.")
  return values.reshape(4, 4)


def write_transform(path: PathLike, transform: np.ndarray) -> pathlib.Path:
  """Writes a 4x4 transform as 4 rows of text, readable back by `read_transform`."""
  path = pathlib.Path(path)
  transform = np.asarray(transform, dtype=np.float64)
  if transform.shape != (4, 4):
    raise InputError(f"transform must be 4x4, got {transform.shape}.")
  path.parent.mkdir(parents=True, exist_ok=True)
  np.savetxt(path, transform, fmt="%.10e")
  return path


def _checked_points(points: np.ndarray, path: pathlib.Path) -> np.ndarray:
  points = np.asarray(points)
  if points.dtype.kind not in "fiu":
    raise PointCloudError(f"{path}: expected numeric coordinates, found dtype {points.dtype}.")
  if points.ndim != 2 or points.shape[1] < 3:
    raise PointCloudError(f"{path}: expected an (N, 3) array of coordinates, found shape "
                          f"{points.shape}.")
  points = np.ascontiguousarray(points[:, :3], dtype=np.float64)
  if points.shape[0] == 0:
    raise PointCloudError(f"{path} holds an empty point cloud (0 points).")
  finite = np.isfinite(points).all(axis=1)
  if not finite.all():
    logger.warning("%s: dropping %d of %d points with non-finite coordinates.", path,
                    int((~finite).sum()), points.shape[0])
    points = points[finite]
    if points.shape[0] == 0:
      raise PointCloudError(f"{path}: every point has non-finite coordinates.")
  return points


def _read_with_open3d(path: pathlib.Path) -> np.ndarray:
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  # open3d only prints a warning on a truncated file and returns the declared number of rows,
  # the missing ones as (0, 0, 0): the header is checked against the file's size first.
  declared = _check_header_against_size(path)
  cloud = o3d.io.read_point_cloud(str(path))
  points = np.asarray(cloud.points)
  if points.shape[0] == 0:
    # open3d returns an empty cloud both for a valid file with no vertices and for garbage; the
    # header tells the two apart so the message can say which.
    if _declared_point_count(path) == 0:
      raise PointCloudError(f"{path} holds an empty point cloud (its header declares 0 points).")
    raise PointCloudError(f"{path} could not be read as a {path.suffix} point cloud (open3d found "
                          "no points: the file is corrupt or not in this format).")
  if declared is not None and points.shape[0] != declared:
    raise PointCloudError(f"{path}: its header declares {declared} points but open3d read "
                          f"{points.shape[0]}; the file is damaged. Re-export or copy it again.")
  return points


_PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
                   "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
                   "float": 4, "float32": 4, "double": 8, "float64": 8}


def _read_header(path: pathlib.Path, end: bytes) -> tuple[list[list[str]], int] | None:
  """The header's lines (as words) and its length in bytes, or None without an `end` line."""
  with open(path, "rb") as f:
    head = f.read(65536)
  lines, offset = [], 0
  for raw in head.split(b"\n")[:-1]:
    offset += len(raw) + 1
    words = raw.decode("ascii", "replace").split()
    lines.append(words)
    if words[:1] == [end.decode()]:
      return lines, offset
  return None


def _truncated(path: pathlib.Path, declared: int, needed: int, have: int, unit: str) -> str:
  return (f"{path} is truncated or its header is wrong: the header declares {declared} points, "
          f"which need {needed} {unit} of data, but the file holds {have}. Copy or export the "
          "file again (an interrupted download or copy cuts a file short).")


def _check_header_against_size(path: pathlib.Path) -> int | None:
  """Checks a .ply/.pcd header's point count against the data the file holds.

  Returns:
    The declared point count, or None where the file has no header this check understands.

  Raises:
    PointCloudError: the file is too short for what its header declares.
  """
  suffix = path.suffix.lower()
  if suffix == ".ply":
    return _check_ply(path)
  if suffix == ".pcd":
    return _check_pcd(path)
  return None


def _check_ply(path: pathlib.Path) -> int | None:
  header = _read_header(path, b"end_header")
  if header is None:
    return None
  lines, offset = header
  fmt = next((w[1] for w in lines if w[:1] == ["format"] and len(w) > 1), None)
  elements = []  # [name, count, fixed row bytes or None for rows holding lists]
  for words in lines:
    if words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
      elements.append([words[1], int(words[2]), 0])
    elif words[:1] == ["property"] and elements and elements[-1][2] is not None:
      size = _PLY_TYPE_BYTES.get(words[1]) if len(words) == 3 else None
      elements[-1][2] = None if size is None else elements[-1][2] + size
  names = [e[0] for e in elements]
  if "vertex" not in names:
    return None
  vertices = elements[names.index("vertex")][1]
  before = elements[:names.index("vertex") + 1]
  if fmt in ("binary_little_endian", "binary_big_endian"):
    if any(size is None for _, _, size in before):
      return vertices  # a list property before the vertices: sizes vary, nothing to compare
    needed = sum(count * size for _, count, size in before)
    have = path.stat().st_size - offset
    if have < needed:
      raise PointCloudError(_truncated(path, vertices, needed, have, "bytes"))
  elif fmt == "ascii":
    needed = sum(count for _, count, _ in before)
    with open(path, "rb") as f:
      f.seek(offset)
      have = sum(1 for line in f if line.strip())
    if have < needed:
      raise PointCloudError(_truncated(path, vertices, needed, have, "lines"))
  return vertices


def _check_pcd(path: pathlib.Path) -> int | None:
  header = _read_header(path, b"DATA")
  if header is None:
    return None
  lines, offset = header
  fields = {w[0]: w[1:] for w in lines if w}
  try:
    points = int(fields["POINTS"][0])
    row = sum(int(s) * int(c) for s, c in zip(fields["SIZE"], fields.get("COUNT") or
                                                 ["1"] * len(fields["SIZE"])))
  except (KeyError, IndexError, ValueError):
    return None
  if fields["DATA"][:1] == ["binary"]:
    have = path.stat().st_size - offset
    if have < points * row:
      raise PointCloudError(_truncated(path, points, points * row, have, "bytes"))
  return points


def _declared_point_count(path: pathlib.Path) -> int | None:
  """The point count a .ply/.pcd header declares, or None when there is no such header."""
  with open(path, "rb") as f:
    head = f.read(4096)
  for line in head.split(b"\n"):
    words = line.strip().split()
    if len(words) == 3 and words[:2] == [b"element", b"vertex"] and words[2].isdigit():
      return int(words[2])
    if len(words) == 2 and words[0] == b"POINTS" and words[1].isdigit():
      return int(words[1])
  return None


def _read_npz(path: pathlib.Path) -> np.ndarray:
  try:
    with np.load(path, allow_pickle=False) as archive:
      names = list(archive.files)
      if "points" in names:
        return archive["points"]
      if len(names) == 1:
        return archive[names[0]]
  except (OSError, ValueError) as e:
    raise PointCloudError(f"{path} is not a readable .npz archive ({e}).") from e
  raise PointCloudError(f"{path}: a point cloud .npz needs an array named 'points'; found "
                        f"{names}.")


def _read_npy(path: pathlib.Path) -> np.ndarray:
  try:
    return np.load(path, allow_pickle=False)
  except (OSError, ValueError) as e:
    raise PointCloudError(f"{path} is not a readable .npy array ({e}).") from e


class _NumpyOnlyUnpickler(pickle.Unpickler):
  """Unpickles numpy arrays and scalars in Python containers and nothing else: a file from the
  internet must not run code (the only globals allowed rebuild arrays, dtypes and scalars)."""

  _ALLOWED = {
      ("numpy.core.multiarray", "_reconstruct"),
      ("numpy._core.multiarray", "_reconstruct"),
      ("numpy.core.multiarray", "scalar"),
      ("numpy._core.multiarray", "scalar"),
      ("numpy", "ndarray"),
      ("numpy", "dtype"),
      ("_codecs", "encode"),
  }

  def find_class(self, module, name):
    if (module, name) not in self._ALLOWED:
      raise pickle.UnpicklingError(f"global {module}.{name} is not allowed (numpy arrays only)")
    if module == "_codecs":
      import codecs  # pylint: disable=g-import-not-at-top
      return codecs.encode
    if name == "_reconstruct":
      return np.zeros(0).__reduce__()[0]  # numpy's own _reconstruct, wherever it lives
    if name == "scalar":
      return np.float64(0).__reduce__()[0]
    return getattr(np, name)


def load_numpy_pickle(path: "str | os.PathLike", what: str = "pickle"):
  """Reads a pickle holding only numpy arrays, scalars and Python containers (lists, dicts, ...).

  Training metadata (Predator's train_info.pkl, GeoTransformer's metadata/train.pkl) and
  SpinNet's released patch files are pickles; any other global (a class, a function: what a
  malicious pickle runs) is refused.

  Raises:
    InputError: one line naming the file and what is wrong with it.
  """
  path = pathlib.Path(path)
  try:
    with open(path, "rb") as f:
      return _NumpyOnlyUnpickler(f).load()
  except FileNotFoundError as e:
    raise InputError(f"{path}: no such {what} file.") from e
  except Exception as e:  # pickle raises many kinds of errors on foreign bytes
    raise InputError(f"{path}: not a readable {what} of numpy arrays ({type(e).__name__}: "
                     f"{e}).") from e


def _read_predator_pth(path: pathlib.Path) -> np.ndarray:
  # Legacy (non-zip) torch.save layout: three header pickles (magic number, protocol version,
  # system info), then the pickled object itself; a numpy array needs no storages after it.
  try:
    with open(path, "rb") as f:
      if f.read(2) == b"PK":
        raise PointCloudError(f"{path} is a zip-format torch file; only the legacy Predator "
                              "format (one pickled numpy array) is supported. Save the array "
                              "with numpy.save instead.")
      f.seek(0)
      for _ in range(3):
        _NumpyOnlyUnpickler(f).load()
      array = _NumpyOnlyUnpickler(f).load()
  except PointCloudError:
    raise
  except Exception as e:  # pickle raises many kinds of errors on foreign bytes
    raise PointCloudError(f"{path} is not a Predator-style .pth holding one numpy array ({e}).") \
        from e
  if not isinstance(array, np.ndarray):
    raise PointCloudError(f"{path}: expected a numpy array, found {type(array).__name__}.")
  return array


# KITTI Velodyne returns lie within ~120 m of the sensor and reflectance is in [0, 1] (some
# converters store 0-255, never negative). Values far outside mean the bytes are not float32 x 4
# records.
_KITTI_MAX_RANGE_M = 1000.0
_KITTI_MAX_REFLECTANCE = 1000.0


def _read_kitti_bin(path: pathlib.Path) -> np.ndarray:
  size = path.stat().st_size
  layout = ("N x 4 little-endian float32 records (x, y, z in metres, then a reflectance in "
            "[0, 1])")
  if size % 16:
    raise PointCloudError(f"{path}: a KITTI Velodyne .bin holds {layout}, i.e. a multiple of 16 "
                          f"bytes; this file has {size}. "
                          "Save other layouts as .npy or .ply instead.")
  with np.errstate(all="ignore"):
    records = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    finite = np.isfinite(records).all(axis=1)
    magnitude = np.abs(np.where(finite[:, None], records, 0.0))
    far = magnitude[:, :3].max(axis=1) > _KITTI_MAX_RANGE_M
    odd_reflectance = (magnitude[:, 3] > _KITTI_MAX_REFLECTANCE) | (records[:, 3] < 0)
  # A float64 file read as float32 gives NaN/huge halves; an (N, 3) float32 file puts
  # coordinates into the reflectance column (and misaligns rows). Either breaks these checks in
  # a large fraction of rows, which real scans never do.
  bad = ~finite | far | odd_reflectance
  if bad.mean() > 0.01:
    raise PointCloudError(
        f"{path}: {int(bad.sum())} of {len(records)} records are implausible for a KITTI Velodyne "
        f".bin, which holds {layout}: "
        f"{int((~finite).sum())} non-finite, {int(far.sum())} beyond {_KITTI_MAX_RANGE_M:g} m, "
        f"{int(odd_reflectance.sum())} with a negative reflectance or one beyond "
        f"{_KITTI_MAX_REFLECTANCE:g}. The "
        "file is probably another layout (float64, or N x 3 without reflectance); save such "
        "points as .npy or .ply, or convert them to N x 4 float32.")
  return records[:, :3]


def _laspy(path: pathlib.Path):
  """The laspy module, or a one-line error naming the optional extra that provides it."""
  try:
    import laspy  # pylint: disable=g-import-not-at-top
  except ImportError:
    raise PointCloudError(f"{path}: reading {path.suffix} files needs laspy, an optional extra "
                          f"of spinnet-jax: {LAS_EXTRA_HINT}") from None
  return laspy


def _open_las(path: pathlib.Path, read_points: bool):
  laspy = _laspy(path)
  try:
    with laspy.open(path) as reader:
      return reader.read() if read_points else reader.header
  except laspy.errors.LaspyException as e:
    if "backend" in str(e).lower():  # a .laz without a LAZ decompressor
      raise PointCloudError(f"{path}: decompressing .laz needs lazrs (or laszip): "
                            f"{LAS_EXTRA_HINT} ({e})") from e
    raise PointCloudError(f"{path} is not a readable LAS/LAZ file ({e}).") from e
  except (OSError, ValueError, EOFError) as e:
    raise PointCloudError(f"{path} is not a readable LAS/LAZ file ({type(e).__name__}: "
                          f"{e}).") from e


def _read_las(path: pathlib.Path) -> np.ndarray:
  las = _open_las(path, read_points=True)
  # x, y, z (not X, Y, Z): the stored integers with the header's scale and offset applied.
  return np.column_stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64),
                          np.asarray(las.z, np.float64)])


@dataclasses.dataclass(frozen=True)
class FileUnit:
  """The linear unit a file's coordinates are in, and where that was read.

  Attributes:
    name: a key of `UNITS` ("m", "ft", "us-ft", ...), or the CRS's own name for any other unit.
    metres: metres per unit (the factor that turns the file's coordinates into metres).
    source: where it was read, for a log line ("its WKT CRS record 'NAD83 / ...'").
  """

  name: str
  metres: float
  source: str


def read_file_unit(path: PathLike) -> Optional[FileUnit]:
  """The linear unit a LAS/LAZ header's coordinate reference system names, else None.

  Read from the header only (no points): with pyproj installed, through laspy's
  `header.parse_crs()`; otherwise from the WKT CRS record's text (its projected and vertical
  systems' UNIT) or the GeoTIFF keys' ProjLinearUnitsGeoKey and VerticalUnitsGeoKey. Nothing is
  guessed: None for other formats, a header without a CRS, a geographic CRS (x, y in degrees), a
  CRS whose unit only pyproj could look up, or x, y and z in different units (logged).

  Raises:
    PointCloudError: a .las/.laz without laspy installed, or an unreadable one.
  """
  path = pathlib.Path(path)
  if path.suffix.lower() not in _LAS_SUFFIXES:
    return None
  return las_header_unit(_open_las(path, read_points=False), path)


# GeoTIFF keys (GeoTIFF 1.1, OGC 19-008r4) and the EPSG codes of the units with a short name.
_GEOKEY_MODEL_TYPE, _GEOKEY_PROJECTED_CRS = 1024, 3072
_GEOKEY_LINEAR_UNITS, _GEOKEY_VERTICAL_UNITS = 3076, 4099
_EPSG_UNITS = {9001: "m", 9002: "ft", 9003: "us-ft", 1025: "mm", 1033: "cm"}
# Substrings of angular unit names (a geographic CRS: x, y in degrees).
_ANGULAR = ("degree", "radian", "grad", "gon", "arc")


def las_header_unit(header, path: PathLike = "LAS file") -> Optional[FileUnit]:
  """`read_file_unit` of a laspy header (anything with `vlrs`, `evlrs` and `parse_crs()`)."""
  records = list(getattr(header, "vlrs", None) or []) + list(getattr(header, "evlrs", None) or [])
  wkt = [r.string for r in records if type(r).__name__ == "WktCoordinateSystemVlr"
         and getattr(r, "string", "")]
  geokeys = {k.id: k.value_offset for r in records if type(r).__name__ == "GeoKeyDirectoryVlr"
             for k in r.geo_keys if k.tiff_tag_location == 0}
  vertical = _EPSG_UNITS.get(geokeys.get(_GEOKEY_VERTICAL_UNITS))
  found = []  # (source, [(unit name, metres per unit) of each linear axis])
  try:
    crs = header.parse_crs()
  except ImportError:  # no pyproj: read the records' text below
    crs = None
  except Exception as e:  # pylint: disable=broad-except  (pyproj's errors on a bad CRS)
    logger.info("%s: its CRS could not be parsed (%s); reading the records' text.", path, e)
    crs = None
  if crs is not None:
    axes = [(a.unit_name, float(a.unit_conversion_factor)) for a in crs.axis_info]
    if any(word in name.lower() for name, _ in axes for word in _ANGULAR):
      logger.info("%s: its CRS %r is geographic (x, y in degrees): no linear unit to use.", path,
                  crs.name)
      return None
    found.append((f"its CRS {crs.name!r} (pyproj)", axes))
  if not found and wkt:
    if _wkt_is_geographic(wkt[0]):
      logger.info("%s: its WKT CRS is geographic (x, y in degrees): no linear unit to use.", path)
      return None
    if _wkt_units(wkt[0]):
      found.append((f"its WKT CRS record {_wkt_name(wkt[0])!r}", _wkt_units(wkt[0])))
  if not found and geokeys:
    if geokeys.get(_GEOKEY_MODEL_TYPE) == 2:
      logger.info("%s: its GeoTIFF keys name a geographic CRS (x, y in degrees): no linear unit "
                  "to use.", path)
      return None
    code = geokeys.get(_GEOKEY_LINEAR_UNITS)
    if code in _EPSG_UNITS:
      found.append((f"its GeoTIFF ProjLinearUnitsGeoKey ({code})",
                    [(_EPSG_UNITS[code], UNITS[_EPSG_UNITS[code]])]))
    elif code is not None or _GEOKEY_PROJECTED_CRS in geokeys:
      what = (f"unit code {code}" if code is not None else
              f"EPSG:{geokeys[_GEOKEY_PROJECTED_CRS]}, whose unit only pyproj can look up")
      logger.info("%s: its GeoTIFF keys name %s: not guessing its unit (pip install pyproj, or "
                  "give the unit).", path, what)
  if not found or not found[0][1]:
    return None
  source, axes = found[0]
  if vertical is not None:
    axes = axes + [(vertical, UNITS[vertical])]
  factors = {round(metres, 12) for _, metres in axes}
  if len(factors) > 1:
    logger.warning("%s: %s gives the axes different units (%s); one scale cannot convert them: "
                   "convert the file, or give the unit.", path, source,
                   ", ".join(dict.fromkeys(name for name, _ in axes)))
    return None
  name, metres = axes[0]
  key = unit_key(metres)
  return FileUnit(key or name, UNITS[key] if key else metres, source)


def unit_key(metres: float) -> Optional[str]:
  """The key of `UNITS` with this many metres per unit (to 1e-8: feet and US feet differ by
  2e-6), or None."""
  return next((key for key, value in UNITS.items() if abs(metres / value - 1) < 1e-8), None)


# WKT groups whose units are not the coordinate axes': the geodetic base (angles, the ellipsoid's
# metres), the projection's parameters (false easting may carry its own unit), datums.
_WKT_SKIPPED = ("GEOGCS", "GEOGCRS", "GEODCRS", "BASEGEOGCRS", "BASEGEODCRS", "GEOCCS", "DATUM",
                "VERT_DATUM", "VDATUM", "VERTICALDATUM", "ELLIPSOID", "SPHEROID", "PRIMEM",
                "PARAMETER", "CONVERSION", "METHOD", "PROJECTION", "USAGE")
_WKT_UNIT = re.compile(r'(?<![A-Z_])(?:LENGTH)?UNIT\s*[\[(]\s*"([^"]*)"\s*,\s*([-+0-9.eE]+)')


def _wkt_group_end(text: str, start: int) -> int:
  """The index just past the group whose opening bracket ends at `start` (quotes skipped)."""
  depth, quoted, i = 1, False, start
  while i < len(text) and depth:
    if text[i] == '"':
      quoted = not quoted
    elif not quoted and text[i] in "[(":
      depth += 1
    elif not quoted and text[i] in "])":
      depth -= 1
    i += 1
  return i


def _wkt_units(text: str) -> list[tuple[str, float]]:
  """The linear UNITs of a WKT (1 or 2) CRS's coordinate systems, in order of appearance."""
  skipped = re.compile(r"\b(" + "|".join(_WKT_SKIPPED) + r")\s*[\[(]")
  kept, i = [], 0
  while (match := skipped.search(text, i)) is not None:
    kept.append(text[i:match.start()])
    i = _wkt_group_end(text, match.end())
  kept.append(text[i:])
  units = []
  for name, value in _WKT_UNIT.findall("".join(kept)):
    try:
      units.append((name, float(value)))
    except ValueError:
      continue
  return units


def _wkt_is_geographic(text: str) -> bool:
  return (re.search(r"\bPROJ(CS|CRS|ECTEDCRS)\s*[\[(]", text) is None
          and re.search(r"\b(GEOGCS|GEOGCRS|GEODCRS|GEOGRAPHICCRS)\s*[\[(]", text) is not None)


def _wkt_name(text: str) -> str:
  match = re.match(r'\s*\w+\s*[\[(]\s*"([^"]*)"', text)
  return match.group(1) if match else text[:40]
