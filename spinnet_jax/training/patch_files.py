"""SpinNet's released 3DMatch training patches (`--config.data.format=spinnet_patches`).

The official `ThreeDMatch/Train/dataset.py` reads `<root>/<split>/` (split `train` or `val`):

- patch files `<prefix>_anc&pos_<P>_<n>_<F>_<index>.pkl`, each a pickled list of (n, 6) arrays,
  one per patch: the anchor patch in columns 0-2 and its positive in 3-5, the keypoint in the
  last row (the network centres each patch on its last row). `index` is the number of fragment
  pairs stored up to and including the file, `P` the patches per pair (20), `n` the points per
  patch (2048); a file holds `(index - previous index) * P` patches;
- `<split>_poses_<P>_<n>_<F>.pkl` beside them: one 4x4 pose per pair, which the loader prepends to
  each patch and the trainer then discards (it is the positive's stored rotation; training uses
  the patches as they are).

Files are read in `index` order; each is a pool that is shuffled (training) and served one batch
at a time, and with `drop_last` the patches left over at a file's end join the next file before
its shuffle; after the last file the stream starts again at the first, dropping the leftovers.
`PatchFileBatches` serves exactly that stream as a pure function of (seed, step), with the
shuffles seeded instead of global (`spinnet_jax.training.pool.PoolSchedule` with the files'
sizes). Unpickling allows numpy arrays only (`spinnet_jax.io.load_numpy_pickle`).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import pathlib
import re
import threading
from typing import Any

import numpy as np

from spinnet_jax.storage import io
from spinnet_jax.errors import InputError
from spinnet_jax.training import pool as pool_lib

logger = logging.getLogger(__name__)

_NAME = re.compile(r"^(?P<prefix>.*)_anc&pos_(?P<per_pair>\d+)_(?P<points>\d+)_(?P<fragments>\d+)"
                   r"_(?P<index>\d+)\.pkl$")
_FILES_IN_MEMORY = 2  # a file and the one whose leftovers it serves


class ReleasedPatchFiles:
  """The patch files of one split, listed and checked without loading them.

  Args:
    root: the folder holding `train/` and `val/` (the official `data/3DMatch/patches`).
    split: 'train' or 'val'.
  """

  def __init__(self, root, split: str):
    self.root, self.split = pathlib.Path(root), split
    self.folder = self.root / split
    if not self.folder.is_dir():
      raise InputError(f"{self.folder} is not a folder: --config.data.root must hold the released "
                       f"patch folders train/ and val/ (<split>/<prefix>_anc&pos_20_2048_<F>_"
                       "<index>.pkl).")
    entries = []
    for path in self.folder.glob("*.pkl"):
      match = _NAME.match(path.name)
      if match:
        entries.append((int(match["index"]), path, match))
    if not entries:
      raise InputError(f"{self.folder} holds no patch files named <prefix>_anc&pos_<patches per "
                       "pair>_<points>_<fragments>_<index>.pkl.")
    entries.sort(key=lambda e: e[0])
    indices = [e[0] for e in entries]
    if len(set(indices)) != len(indices) or indices[0] < 1:
      raise InputError(f"{self.folder}: the patch files' indices {indices[:10]} must be distinct "
                       "and positive (each is the number of pairs stored up to that file).")
    self.files = [e[1] for e in entries]
    first = entries[0][2]
    self.per_pair, self.points = int(first["per_pair"]), int(first["points"])
    for _, path, match in entries:
      if (int(match["per_pair"]), int(match["points"])) != (self.per_pair, self.points):
        raise InputError(f"{path}: {match['per_pair']} patches per pair of {match['points']} "
                         f"points, where {self.files[0].name} has {self.per_pair} of "
                         f"{self.points}; one split holds one kind of patch file.")
    self.num_fragments = int(entries[-1][2]["fragments"])
    self.pair_bounds = [0] + indices
    self.sizes = [(b - a) * self.per_pair for a, b in zip(self.pair_bounds, indices)]
    self.num_patches = sum(self.sizes)
    self.poses_file = self.folder / (f"{split}_poses_{self.per_pair}_{self.points}_"
                                     f"{self.num_fragments}.pkl")

  def load(self, f: int) -> np.ndarray:
    """File f's patches as one (patches, n, 6) float32 array, checked against its name."""
    path = self.files[f]
    patches = io.load_numpy_pickle(path, "SpinNet patch file")
    if not isinstance(patches, (list, tuple)) or not patches:
      raise InputError(f"{path}: expected a list of (n, 6) patch arrays, found "
                       f"{type(patches).__name__}.")
    if len(patches) != self.sizes[f]:
      raise InputError(f"{path}: holds {len(patches)} patches; its name says "
                       f"{self.pair_bounds[f + 1] - self.pair_bounds[f]} pairs x {self.per_pair} "
                       f"= {self.sizes[f]}.")
    bad = next((i for i, p in enumerate(patches) if not isinstance(p, np.ndarray)
                or p.shape != (self.points, 6)), None)
    if bad is not None:
      found = getattr(patches[bad], "shape", type(patches[bad]).__name__)
      raise InputError(f"{path}: patch {bad} is {found}, expected a ({self.points}, 6) array "
                       "(anchor xyz | positive xyz).")
    stacked = np.stack(patches).astype(np.float32)
    if not np.isfinite(stacked).all():
      raise InputError(f"{path}: holds non-finite coordinates (patch "
                       f"{int(np.flatnonzero(~np.isfinite(stacked).all(axis=(1, 2)))[0])}).")
    return stacked

  def check_poses(self) -> None:
    """The poses file, where present, lists one pose per stored pair (the trainer discards them)."""
    if not self.poses_file.exists():
      logger.info("%s is absent; it is not needed (the published trainer discards the poses).",
                  self.poses_file)
      return
    poses = io.load_numpy_pickle(self.poses_file, "SpinNet poses file")
    if len(poses) != self.pair_bounds[-1]:
      raise InputError(f"{self.poses_file}: {len(poses)} poses for {self.pair_bounds[-1]} pairs "
                       "in the patch files.")

  def describe(self) -> dict[str, Any]:
    listing = "\n".join(f"{p.name}:{n}" for p, n in zip(self.files, self.sizes))
    return {"dataset": "spinnet_patches", "root": str(self.folder), "files": len(self.files),
            "patches_per_pair": self.per_pair, "points_per_patch": self.points,
            "num_patches": self.num_patches,
            "files_sha256": hashlib.sha256(listing.encode()).hexdigest()}


class PatchFileBatches:
  """Batches of the released patches in the official loader's order: `batch(step)` is pure.

  Args:
    files: the split's `ReleasedPatchFiles`.
    batch_size: patches per batch (published: 76).
    points_per_patch: the preset's; must be the files' (2048 for the released set).
    shuffle: shuffle each file (training) or not (validation), seeded by `seed`.
  """

  def __init__(self, files: ReleasedPatchFiles, *, batch_size: int, points_per_patch: int,
               shuffle: bool, seed: int):
    if points_per_patch != files.points:
      raise InputError(f"{files.folder}: the patch files hold {files.points} points per patch; "
                       f"the config's preset takes {points_per_patch}. Set "
                       f"--config.preset.points_per_patch={files.points}.")
    files.check_poses()
    self.files = files
    self.batch_size = batch_size
    self.schedule = pool_lib.PoolSchedule(files.num_patches, anchors_per_pair=1,
                                          batch_size=batch_size, shuffle=shuffle, seed=seed,
                                          file_sizes=files.sizes)
    self.steps_per_epoch = self.schedule.steps_per_epoch
    self._loaded: collections.OrderedDict = collections.OrderedDict()
    self._lock = threading.Lock()

  def _file(self, f: int) -> np.ndarray:
    with self._lock:
      if f in self._loaded:
        self._loaded.move_to_end(f)
        return self._loaded[f]
    patches = self.files.load(f)
    with self._lock:
      self._loaded[f] = patches
      while len(self._loaded) > _FILES_IN_MEMORY:
        self._loaded.popitem(last=False)
    return patches

  def batch(self, step: int, rows: slice = slice(None)) -> dict[str, np.ndarray]:
    """Batch `step` as `PatchBatches.batch` gives it: offsets from, and keypoints at,
    the last row."""
    slots = self.schedule.slots(step)[rows]
    which, rows_in_file = self.schedule.locate(slots)
    patches = np.empty((len(slots), self.files.points, 6), np.float32)
    for f in dict.fromkeys(which.tolist()):
      where = np.flatnonzero(which == f)
      patches[where] = self._file(f)[rows_in_file[where]]
    anchors, positives = patches[..., :3], patches[..., 3:]
    return {"anchor_offsets": anchors - anchors[:, -1:], "positive_offsets": positives -
            positives[:, -1:], "anchor_keypoints": anchors[:, -1].copy(),
            "positive_keypoints": positives[:, -1].copy()}
