"""3DMatch and 3DLoMatch test sets in the layout SpinNet distributes.

Layout under the data root (SpinNet's `data/3DMatch`):

  fragments/<scene>/cloud_bin_<i>.ply            (or .npz with `points`, .pth, .npy, .pcd)
  fragments/<scene>-evaluation/gt.log, gt.info   (3DMatch ground truth)
  fragments/<scene>-evaluation-3DLoMatch/gt.log, gt.info   (3DLoMatch; Predator's
      `benchmarks/3DLoMatch/<scene>/` beside `fragments/` is accepted too)
  intermediate-files-real/<scene>/cloud_bin_<i>.keypts.bin   (optional keypoints: float32 count,
      then count x 3 coordinates), or fragments/<scene>/01_Keypoints/cloud_bin_<i>Keypoints.txt
      (3DSmoothNet index files)

gt.log holds `i j N` and a 4x4 M with x_i = M x_j: fragment j is the source, i the target.
gt.info holds the 6x6 information matrix of each pair for the registration-recall RMSE.
Registration recall leaves out consecutive fragments (j = i + 1), as the benchmark does.
"""

from __future__ import annotations

import logging
import pathlib
import re
from typing import Iterable, Optional

import numpy as np

from spinnet_jax.storage import io
from spinnet_jax.datasets.base import (DatasetLayoutError, FragmentPair, RegistrationDataset,
                                       sample_keypoints, subsample_keypoints)
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

SCENES = (
    "7-scenes-redkitchen",
    "sun3d-home_at-home_at_scan1_2013_jan_1",
    "sun3d-home_md-home_md_scan9_2012_sep_30",
    "sun3d-hotel_uc-scan3",
    "sun3d-hotel_umd-maryland_hotel1",
    "sun3d-hotel_umd-maryland_hotel3",
    "sun3d-mit_76_studyroom-76-1studyroom2",
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika",
)
FRAGMENT_SUFFIXES = (".ply", ".npz", ".pth", ".npy", ".pcd")  # preferred first
_FRAGMENT = re.compile(r"^(cloud_bin_\d+)(\.ply|\.npz|\.pth|\.npy|\.pcd)$")


def read_gt_log(path) -> list[tuple[int, int, int, np.ndarray]]:
  """Reads a 3DMatch/ETH `gt.log`: entries (i, j, num_fragments, M) with x_i = M x_j."""
  return [(i, j, n, matrix.reshape(4, 4)) for i, j, n, matrix in _read_blocks(path, 4)]


def read_gt_info(path) -> dict[tuple[int, int], np.ndarray]:
  """Reads a 3DMatch `gt.info`: {(i, j): (6, 6) information matrix}."""
  return {(i, j): matrix.reshape(6, 6) for i, j, _, matrix in _read_blocks(path, 6)}


def _read_blocks(path, rows: int):
  path = pathlib.Path(path)
  if not path.exists():
    raise FileNotFoundError(f"Ground-truth file not found: {path}")
  lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
  if len(lines) % (rows + 1):
    raise InputError(f"{path}: expected blocks of one 'i j N' line and {rows} rows of {rows} "
                     f"numbers; {len(lines)} non-empty lines do not divide into them.")
  blocks = []
  for start in range(0, len(lines), rows + 1):
    header = lines[start]
    body = np.array(lines[start + 1:start + 1 + rows], dtype=np.float64)
    if len(header) < 3 or body.shape != (rows, rows):
      raise InputError(f"{path}, line {start + 1}: malformed block (header {header}).")
    blocks.append((int(header[0]), int(header[1]), int(header[2]), body))
  return blocks


def write_gt_log(path, entries: Iterable[tuple[int, int, int, np.ndarray]]) -> None:
  """Writes `gt.log` entries (i, j, num_fragments, M) in the benchmark's text format."""
  _write_blocks(path, entries, 4)


def write_gt_info(path, entries: Iterable[tuple[int, int, int, np.ndarray]]) -> None:
  """Writes `gt.info` entries (i, j, num_fragments, 6x6 information)."""
  _write_blocks(path, entries, 6)


def _write_blocks(path, entries, rows):
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  with open(path, "w") as f:
    for i, j, n, matrix in entries:
      f.write(f"{i}\t {j}\t {n}\t\n")
      for row in np.asarray(matrix, dtype=np.float64).reshape(rows, rows):
        f.write("\t ".join(f"{v: .8e}" for v in row) + "\t\n")


def read_keypts_bin(path) -> np.ndarray:
  """Reads SpinNet's `cloud_bin_<i>.keypts.bin`: float32 count, then count x 3 coordinates."""
  values = np.fromfile(path, dtype=np.float32)
  if values.size < 1 or values.size != 1 + 3 * int(values[0]):
    raise InputError(f"{path}: expected a float32 count followed by count x 3 coordinates "
                     f"({values.size} values found).")
  return values[1:].reshape(-1, 3).astype(np.float64)


def write_keypts_bin(path, keypoints: np.ndarray) -> None:
  keypoints = np.asarray(keypoints, dtype=np.float32).reshape(-1, 3)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  np.concatenate([[np.float32(len(keypoints))], keypoints.ravel()]).astype(np.float32).tofile(path)


def fragment_index(name: str) -> int:
  """The i of "cloud_bin_<i>" (also of "seq-01/cloud_bin_<i>")."""
  return int(name.rsplit("_", 1)[-1])


def scene_fragments(scene_dir) -> dict[str, pathlib.Path]:
  """Every fragment of a scene folder: name ("cloud_bin_3", "seq-01/cloud_bin_3") -> its file.

  The one 3DMatch fragment reader, used by the test pairs and the training pairs alike: files
  `cloud_bin_<i>` with a suffix of FRAGMENT_SUFFIXES in `scene_dir` and its `seq-*/` subfolders
  (the raw training layout), one file per fragment (the first suffix in FRAGMENT_SUFFIXES order
  where several copies exist), sorted by subfolder and index.
  """
  scene_dir = pathlib.Path(scene_dir)
  found, rank = {}, {}
  if not scene_dir.is_dir():
    return found
  for folder in [scene_dir] + sorted(p for p in scene_dir.glob("seq-*") if p.is_dir()):
    prefix = "" if folder == scene_dir else folder.name + "/"
    for path in folder.iterdir():
      match = _FRAGMENT.match(path.name)
      if not match:
        continue
      name = prefix + match.group(1)
      order = FRAGMENT_SUFFIXES.index(match.group(2))
      if name not in found or order < rank[name]:
        found[name], rank[name] = path, order
  return dict(sorted(found.items(), key=lambda kv: (kv[0].rpartition("/")[0],
                                                    fragment_index(kv[0]))))


def read_fragment_pose(path_without_suffix: pathlib.Path) -> np.ndarray:
  """The (4, 4) fragment-to-scene pose from `<name>.info.txt` (3DMatch) or `<name>.pose.npy`."""
  info = path_without_suffix.with_name(path_without_suffix.name + ".info.txt")
  npy = path_without_suffix.with_name(path_without_suffix.name + ".pose.npy")
  if info.exists():
    try:
      # First line: "scene seq first_frame last_frame"; then the 4 x 4 pose.
      pose = np.loadtxt(info, skiprows=1, dtype=np.float64)
    except ValueError as e:
      raise InputError(f"{info}: could not read a 4x4 pose after the header line ({e}).") from e
  elif npy.exists():
    pose = np.load(npy)
  else:
    raise DatasetLayoutError(f"No pose for fragment {path_without_suffix}: expected {info.name} "
                             f"(3DMatch) or {npy.name} beside it.")
  pose = np.asarray(pose, np.float64)
  if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
    raise InputError(f"The pose of {path_without_suffix} is not a finite 4x4 matrix "
                     f"(shape {pose.shape}).")
  return pose


class ThreeDMatch(RegistrationDataset):
  """The 3DMatch (or 3DLoMatch) test pairs of every scene found under `root`."""

  name = "3dmatch"
  default_preset = "3dmatch"
  success_criterion = "rmse"

  def __init__(self, root, *, benchmark: str = "3DMatch",
               scenes: Optional[Iterable[str]] = None, seed: int = 0):
    if benchmark not in ("3DMatch", "3DLoMatch"):
      raise InputError(f"benchmark must be '3DMatch' or '3DLoMatch', got {benchmark!r}.")
    self.root = pathlib.Path(root)
    self.benchmark = benchmark
    self.name = benchmark.lower()
    fragments_dir = self.root / "fragments"
    if not fragments_dir.is_dir():
      raise DatasetLayoutError(_layout_message(self.root, f"no folder {fragments_dir}"))
    if scenes is None:
      scenes = [s for s in SCENES if (fragments_dir / s).is_dir()]
      scenes += sorted(p.name for p in fragments_dir.iterdir() if p.is_dir() and p.name not in
                       SCENES and not p.name.endswith(("-evaluation", "-evaluation-3DLoMatch"))
                       and self._gt_dir(p.name) is not None)
    scenes = list(scenes)
    if not scenes:
      raise DatasetLayoutError(_layout_message(self.root, "no scene folders under fragments/"))
    self._files: dict = {}
    pairs, missing = [], []
    for scene in scenes:
      gt_dir = self._gt_dir(scene)
      if gt_dir is None:
        raise DatasetLayoutError(_layout_message(
            self.root, f"scene {scene!r} has no {benchmark} gt.log (looked in "
            f"fragments/{scene}-evaluation{'' if benchmark == '3DMatch' else '-3DLoMatch'}/ and "
            f"benchmarks/{benchmark}/{scene}/)"))
      infos = read_gt_info(gt_dir / "gt.info") if (gt_dir / "gt.info").exists() else {}
      for i, j, _, matrix in read_gt_log(gt_dir / "gt.log"):
        source, target = f"cloud_bin_{j}", f"cloud_bin_{i}"
        for name in (source, target):
          if self._fragment_file(scene, name) is None:
            missing.append(f"fragments/{scene}/{name}")
        pairs.append(FragmentPair(scene=scene, source=source, target=target, transform=matrix,
                                  information=infos.get((i, j)),
                                  registration_eligible=j > i + 1))
    if missing:
      shown = sorted(set(missing))
      raise DatasetLayoutError(_layout_message(
          self.root, f"{len(shown)} fragments listed in gt.log are missing, e.g. "
          f"{', '.join(shown[:5])} (with one of the suffixes {', '.join(FRAGMENT_SUFFIXES)})"))
    super().__init__(pairs, seed=seed)
    with_files = [s for s in scenes if self._has_keypoint_files(s)]
    without = [s for s in scenes if s not in with_files]
    if without:
      logger.info("No keypoint files for %d scene(s) (%s): sampling --num_keypoints random "
                   "points per fragment with the seed.", len(without), ", ".join(without))
    self.keypoint_source = (
        "benchmark keypoint files (intermediate-files-real/*.keypts.bin or 01_Keypoints), "
        "seeded subset" if not without else
        f"seeded random points per fragment for {len(without)} of {len(scenes)} scenes (no "
        "keypoint files found)" + (f"; keypoint files for {', '.join(with_files)}"
                                   if with_files else ""))

  def _gt_dir(self, scene: str) -> Optional[pathlib.Path]:
    suffix = "-evaluation" if self.benchmark == "3DMatch" else "-evaluation-3DLoMatch"
    for candidate in (self.root / "fragments" / f"{scene}{suffix}",
                      self.root / "benchmarks" / self.benchmark / scene):
      if (candidate / "gt.log").exists():
        return candidate
    return None

  def _fragment_file(self, scene: str, name: str) -> Optional[pathlib.Path]:
    if scene not in self._files:
      self._files[scene] = scene_fragments(self.root / "fragments" / scene)
    return self._files[scene].get(name)

  def _keypoint_file(self, scene: str, name: str) -> Optional[pathlib.Path]:
    for candidate in (self.root / "intermediate-files-real" / scene / f"{name}.keypts.bin",
                      self.root / "fragments" / scene / "01_Keypoints" / f"{name}Keypoints.txt"):
      if candidate.exists():
        return candidate
    return None

  def _has_keypoint_files(self, scene: str) -> bool:
    return any(self._keypoint_file(s, n) is not None for s, n in self.fragments if s == scene)

  def has_keypoint_file(self, key):
    return self._keypoint_file(*key) is not None

  def load_points(self, key):
    return io.read_point_cloud(self._fragment_file(*key))

  def keypoints(self, key, points, num_keypoints):
    path = self._keypoint_file(*key)
    seed = self.seed_of(key, points)
    if path is None:
      return sample_keypoints(points, num_keypoints, seed=seed)
    if path.suffix == ".bin":
      keypoints = read_keypts_bin(path)
    else:
      indices = np.loadtxt(path, dtype=np.int64, ndmin=1)
      if indices.size and (indices.min() < 0 or indices.max() >= len(points)):
        raise InputError(f"{path}: keypoint index {indices.max()} is out of range for a "
                         f"fragment of {len(points)} points.")
      keypoints = points[indices]
    return subsample_keypoints(keypoints, num_keypoints, seed)

  def describe_protocol(self):
    protocol = super().describe_protocol()
    protocol.update(benchmark=self.benchmark, root=str(self.root),
                    registration_pairs="non-consecutive pairs (j > i + 1) with a gt.info entry")
    return protocol


def layout_from_predator(fragments_root, benchmarks_root, out_dir, *,
                         suffix: str = ".npz") -> pathlib.Path:
  """Lays Predator-style data out in SpinNet's layout, keeping the pairs whose fragments exist.

  Args:
    fragments_root: folder of `<scene>/cloud_bin_<i><suffix>` (Predator's `test/` or a subset).
    benchmarks_root: folder of `3DMatch/<scene>/gt.log, gt.info` and `3DLoMatch/...`.
    out_dir: where `fragments/<scene>/...` and `fragments/<scene>-evaluation[-3DLoMatch]/` go;
      fragments are symbolic links, so nothing is copied.
    suffix: which fragment files to link.

  Returns:
    `out_dir`.
  """
  fragments_root, benchmarks_root = pathlib.Path(fragments_root), pathlib.Path(benchmarks_root)
  out_dir = pathlib.Path(out_dir)
  for scene_dir in sorted(p for p in fragments_root.iterdir() if p.is_dir()):
    present = {fragment_index(p.stem) for p in scene_dir.glob(f"cloud_bin_*{suffix}")}
    if not present:
      continue
    target = out_dir / "fragments" / scene_dir.name
    target.mkdir(parents=True, exist_ok=True)
    for i in sorted(present):
      link = target / f"cloud_bin_{i}{suffix}"
      if not link.exists():
        link.symlink_to((scene_dir / f"cloud_bin_{i}{suffix}").resolve())
    for benchmark, folder in (("3DMatch", "-evaluation"), ("3DLoMatch", "-evaluation-3DLoMatch")):
      gt_dir = benchmarks_root / benchmark / scene_dir.name
      if not (gt_dir / "gt.log").exists():
        continue
      keep = [e for e in read_gt_log(gt_dir / "gt.log") if e[0] in present and e[1] in present]
      infos = read_gt_info(gt_dir / "gt.info")
      eval_dir = out_dir / "fragments" / f"{scene_dir.name}{folder}"
      write_gt_log(eval_dir / "gt.log", keep)
      write_gt_info(eval_dir / "gt.info", [(i, j, n, infos[(i, j)]) for i, j, n, _ in keep])
  return out_dir


def _layout_message(root: pathlib.Path, problem: str) -> str:
  return (f"{root} does not match the 3DMatch layout SpinNet distributes: {problem}. Expected "
          "fragments/<scene>/cloud_bin_<i>.ply (or .npz/.pth/.npy), "
          "fragments/<scene>-evaluation/gt.log and gt.info (3DLoMatch: "
          "fragments/<scene>-evaluation-3DLoMatch/ or benchmarks/3DLoMatch/<scene>/), and "
          "optionally intermediate-files-real/<scene>/cloud_bin_<i>.keypts.bin.")
