"""3DMatch training pairs in the Predator / GeoTransformer layout (`--config.data.format=predator`).

Two distributions of the same data (2.5 cm fragments as `.pth` files, pairs listed in a pickle):

- GeoTransformer: `--config.data.root` at its `data/3DMatch` folder, holding
  `metadata/train.pkl` and `metadata/val.pkl` (lists of dicts: `pcd0`, `pcd1` paths under
  `data/`, `rotation`, `translation`, `overlap`, `scene_name`, `frag_id0`, `frag_id1`) and
  `data/train/<scene>/cloud_bin_<i>.pth`. Its transform maps pcd1 into pcd0's frame
  (pcd0 = pcd1 @ R.T + t), so pcd1 is the source.
- Predator: `--config.data.root` at its data folder (`data/indoor`, holding
  `train/<scene>/cloud_bin_<i>.pth`) and `--config.data.metadata` at its `train_info.pkl` (a dict
  of `src`, `tgt` paths under the root, `rot` (N, 3, 3), `trans` (N, 3, 1), `overlap`), with
  `val_info.pkl` beside it for validation. Its transform maps src into tgt's frame.

Validation is each distribution's own: `val.pkl` / `val_info.pkl`. Pairs are kept where the listed
overlap exceeds `min_overlap` (SpinNet trains on pairs above 30 %; both lists go down to 10 %, set
--config.data.min_overlap=0.1 to keep them all). `.pth` files are read without torch
(`spinnet_jax.io`), pickles with numpy arrays allowed and nothing else.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from spinnet_jax.storage import io
from spinnet_jax.datasets.base import DatasetLayoutError, FragmentPair, RegistrationDataset
from spinnet_jax.errors import InputError


def _transform(rotation, translation, where: str) -> np.ndarray:
  rotation = np.asarray(rotation, np.float64)
  translation = np.asarray(translation, np.float64).reshape(-1)
  if rotation.shape != (3, 3) or translation.shape != (3,) or not (
      np.isfinite(rotation).all() and np.isfinite(translation).all()):
    raise InputError(f"{where}: expected a finite 3x3 rotation and a 3-vector translation, got "
                     f"shapes {rotation.shape} and {translation.shape}.")
  if abs(np.linalg.det(rotation) - 1) > 1e-3:
    raise InputError(f"{where}: the rotation's determinant is {np.linalg.det(rotation):.4f}, "
                     "not 1.")
  transform = np.eye(4)
  transform[:3, :3], transform[:3, 3] = rotation, translation
  return transform


def _entries_geotransformer(metadata, path: pathlib.Path) -> list[tuple[str, str, Any, Any, Any]]:
  """(source path, target path, rotation, translation, overlap) from GeoTransformer's list."""
  if not isinstance(metadata, list) or not all(isinstance(m, dict) for m in metadata):
    raise InputError(f"{path}: expected GeoTransformer's metadata, a list of dicts with pcd0, "
                     f"pcd1, rotation, translation, overlap; found {type(metadata).__name__}.")
  needed = ("pcd0", "pcd1", "rotation", "translation", "overlap")
  for i, entry in enumerate(metadata):
    missing = [k for k in needed if k not in entry]
    if missing:
      raise InputError(f"{path}: entry {i} lacks {missing} (GeoTransformer metadata has {needed}).")
  # GeoTransformer's ThreeDMatchPairDataset loads pcd0 as ref_points and pcd1 as src_points, with
  # ref_points = src_points @ rotation.T + translation (its threedmatch/dataset.py, lines 71 and
  # 105-106 at 73e1439): pcd1 is the source, and (R, t) maps it into pcd0's frame.
  return [(m["pcd1"], m["pcd0"], m["rotation"], m["translation"], m["overlap"]) for m in metadata]


def _entries_predator(info, path: pathlib.Path) -> list[tuple[str, str, Any, Any, Any]]:
  needed = ("src", "tgt", "rot", "trans", "overlap")
  if not isinstance(info, dict) or any(k not in info for k in needed):
    keys = sorted(info) if isinstance(info, dict) else type(info).__name__
    raise InputError(f"{path}: expected Predator's info dict with keys {needed}; found {keys}.")
  sizes = {k: len(info[k]) for k in needed}
  if len(set(sizes.values())) != 1:
    raise InputError(f"{path}: its lists differ in length {sizes}.")
  return list(zip(info["src"], info["tgt"], info["rot"], info["trans"], info["overlap"]))


def metadata_files(root, metadata: str = "") -> tuple[dict[str, pathlib.Path], pathlib.Path, str]:
  """({'train': path, 'val': path}, folder the listed paths are under,
  'geotransformer'|'predator')."""
  root = pathlib.Path(root)
  if metadata:
    train = pathlib.Path(metadata)
    val = train.with_name(train.name.replace("train", "val"))
    if val == train:
      raise InputError(f"--config.data.metadata={train}: name the train_info.pkl file; "
                       "val_info.pkl is read from beside it.")
    return {"train": train, "val": val}, root, "predator"
  files = {split: root / "metadata" / f"{split}.pkl" for split in ("train", "val")}
  if not files["train"].exists():
    raise DatasetLayoutError(
        f"{files['train']} not found. For GeoTransformer's layout point --config.data.root at "
        "its data/3DMatch folder (metadata/train.pkl, metadata/val.pkl, data/train/<scene>/"
        "cloud_bin_<i>.pth); for Predator's, at its data folder with "
        "--config.data.metadata=<its configs/indoor/train_info.pkl>.")
  return files, root / "data", "geotransformer"


class PredatorPairs(RegistrationDataset):
  """The pairs of one split of a Predator / GeoTransformer metadata file, with their fragments.

  Args:
    root: GeoTransformer's `data/3DMatch` folder, or Predator's data folder with `metadata`.
    split: 'train' or 'val'.
    metadata: Predator's `train_info.pkl` ('' for GeoTransformer's `<root>/metadata/`).
    min_overlap: pairs whose listed overlap is at most this are left out.
  """

  name = "3dmatch_predator"

  def __init__(self, root, split: str, *, metadata: str = "", min_overlap: float = 0.3,
               seed: int = 0):
    files, self.data_root, self.layout = metadata_files(root, metadata)
    self.metadata_file = files[split]
    if not self.metadata_file.exists():
      raise DatasetLayoutError(f"{self.metadata_file} not found: the {split} split of the "
                               f"{self.layout} layout is read from it.")
    listed = io.load_numpy_pickle(self.metadata_file, f"{self.layout} metadata")
    read = _entries_predator if self.layout == "predator" else _entries_geotransformer
    entries = read(listed, self.metadata_file)
    self.min_overlap = float(min_overlap)
    self.files: dict[tuple[str, str], pathlib.Path] = {}
    pairs = []
    for i, (source, target, rotation, translation, overlap) in enumerate(entries):
      if float(overlap) <= self.min_overlap:
        continue
      keys = [self._key(p, f"{self.metadata_file} entry {i}") for p in (source, target)]
      pairs.append(FragmentPair(
          scene=keys[0][0], source=keys[0][1], target=keys[1][1],
          transform=_transform(rotation, translation, f"{self.metadata_file} entry {i}"),
          overlap=float(overlap)))
    if not pairs:
      best = max((float(e[4]) for e in entries), default=0.0)
      raise InputError(f"{self.metadata_file}: no pair has an overlap above {self.min_overlap} "
                       f"(largest {best:.3f}); lower --config.data.min_overlap.")
    missing = sorted(str(p) for p in self.files.values() if not p.is_file())
    if missing:
      raise DatasetLayoutError(f"{len(missing)} fragment file(s) listed in {self.metadata_file} "
                               f"are missing under {self.data_root}, e.g. {missing[:3]}.")
    super().__init__(pairs, seed=seed)

  def _key(self, relative: str, where: str) -> tuple[str, str]:
    path = pathlib.PurePosixPath(str(relative))
    if path.suffix != ".pth" or len(path.parts) < 2:
      raise InputError(f"{where}: expected a fragment path like train/<scene>/cloud_bin_<i>.pth, "
                       f"got {relative!r}.")
    key = (path.parent.name, path.stem)
    other = self.files.setdefault(key, self.data_root / path)
    if other != self.data_root / path:
      raise InputError(f"{where}: {relative} and {other} name the same fragment {key}.")
    return key

  def load_points(self, key):
    return io.read_point_cloud(self.files[key])

  def describe(self) -> dict[str, Any]:
    return {"dataset": self.name, "layout": self.layout, "metadata": str(self.metadata_file),
            "root": str(self.data_root), "min_overlap": self.min_overlap,
            "num_pairs": len(self.pairs)}
