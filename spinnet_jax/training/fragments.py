"""3DMatch training pairs from the raw fragment layout, with their overlaps computed once
and cached.

`<root>/<scene>/cloud_bin_<i>.{ply,npz,...}` with a pose per fragment (`cloud_bin_<i>.info.txt`
or `cloud_bin_<i>.pose.npy`, also under `<scene>/seq-XX/`): every pair of a scene whose overlap
exceeds `min_overlap` (30 %) is a training pair. Overlaps are computed once per scene (with a
progress bar) and cached under `$SPINNET_JAX_HOME/overlap`, keyed by the fragment files and the
settings.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
from typing import Any, Sequence

import numpy as np
import open3d as o3d
import tqdm

from spinnet_jax import files
from spinnet_jax.storage import io
from spinnet_jax.datasets.base import DatasetLayoutError, FragmentPair, RegistrationDataset
from spinnet_jax.datasets.threedmatch import read_fragment_pose, scene_fragments
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

_OVERLAP_CACHE_VERSION = 1


def _voxel_points(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
  return cloud.voxel_down_sample(voxel) if voxel > 0 else cloud


class ThreeDMatchFragments(RegistrationDataset):
  """3DMatch-style training pairs from raw fragments with per-fragment poses.

  Pairs (i < j) of a scene whose overlap (the share of fragment i's points, voxel-downsampled at
  `overlap_radius`, that have a point of fragment j within `overlap_radius` in the scene frame,
  the published `cal_overlap.py` measure) exceeds `min_overlap`. Overlaps are cached in
  `cache_dir`, keyed by the fragment files (names, sizes, modification times) and the settings.
  """

  name = "3dmatch_train"

  def __init__(self, root, scenes: Sequence[str], *, min_overlap: float = 0.3,
               overlap_radius: float = 0.03, cache_dir=None, seed: int = 0):
    self.root = pathlib.Path(root)
    if not self.root.is_dir():
      raise DatasetLayoutError(f"3DMatch training data not found: {self.root} is not a folder. "
                               "Expected <root>/<scene>/cloud_bin_<i>.ply (or .npz) with "
                               "cloud_bin_<i>.info.txt or cloud_bin_<i>.pose.npy beside each.")
    missing = [s for s in scenes if not (self.root / s).is_dir()]
    if missing:
      present = sorted(p.name for p in self.root.iterdir() if p.is_dir())[:12]
      raise DatasetLayoutError(f"{self.root} lacks the scene folders {missing}; it has "
                               f"{present}. Set --config.data.train_scenes/val_scenes to the "
                               "scenes you have, or point --config.data.root at the 3DMatch "
                               "training fragments (<root>/<scene>/cloud_bin_<i>.ply).")
    self.min_overlap = float(min_overlap)
    self.overlap_radius = float(overlap_radius)
    self.cache_dir = pathlib.Path(cache_dir) if cache_dir else _default_cache_dir()
    self.files: dict[tuple[str, str], pathlib.Path] = {}
    self.poses: dict[tuple[str, str], np.ndarray] = {}
    pairs = []
    for scene in scenes:
      fragments = scene_fragments(self.root / scene)
      if len(fragments) < 2:
        raise DatasetLayoutError(f"Scene {self.root / scene} holds {len(fragments)} fragment "
                                 "files (cloud_bin_<i>.ply/.npz/...); a training scene needs at "
                                 "least two.")
      for name, path in fragments.items():
        self.files[(scene, name)] = path
        self.poses[(scene, name)] = read_fragment_pose(path.with_suffix(""))
      overlaps = self._scene_overlaps(scene, fragments)
      kept = [(key, ratio) for key, ratio in overlaps.items() if ratio > self.min_overlap]
      if not kept:
        best = max(overlaps.items(), key=lambda kv: kv[1], default=(("-", "-"), 0.0))
        raise InputError(f"Scene {self.root / scene} has no fragment pair with overlap above "
                         f"{self.min_overlap:.0%} (best: {best[0][0]} / {best[0][1]} at "
                         f"{best[1]:.1%}); drop it from the scene list or check its poses.")
      for (first, second), ratio in kept:
        transform = np.linalg.inv(self.poses[(scene, second)]) @ self.poses[(scene, first)]
        pairs.append(FragmentPair(scene=scene, source=first, target=second, transform=transform,
                                  overlap=ratio))
    super().__init__(pairs, seed=seed)

  def load_points(self, key):
    return io.read_point_cloud(self.files[key])

  def _cache_path(self, scene: str, fragments: dict[str, pathlib.Path]) -> pathlib.Path:
    digest = hashlib.sha256()
    digest.update(json.dumps([_OVERLAP_CACHE_VERSION, str(self.root.resolve()), scene,
                              self.overlap_radius]).encode())
    for name, path in fragments.items():
      stat = path.stat()
      digest.update(f"{name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return self.cache_dir / f"{scene}-{digest.hexdigest()[:16]}.json"

  def _scene_overlaps(self, scene, fragments) -> dict[tuple[str, str], float]:
    cache = self._cache_path(scene, fragments)
    if cache.exists():
      stored = json.loads(cache.read_text())
      return {tuple(k.split("|")): v for k, v in stored["overlaps"].items()}
    clouds, boxes = {}, {}
    for name, path in fragments.items():
      pose = self.poses[(scene, name)]
      world = io.read_point_cloud(path) @ pose[:3, :3].T + pose[:3, 3]
      clouds[name] = _voxel_points(world, self.overlap_radius)
      boxes[name] = (world.min(axis=0) - self.overlap_radius,
                     world.max(axis=0) + self.overlap_radius)
    names = list(fragments)
    candidates = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
                  if np.all(boxes[a][0] <= boxes[b][1]) and np.all(boxes[b][0] <= boxes[a][1])]
    overlaps = {}
    for a, b in tqdm.tqdm(candidates, desc=f"overlap {scene}", disable=None, leave=False):
      distances = np.asarray(clouds[a].compute_point_cloud_distance(clouds[b]))
      overlaps[(a, b)] = float(np.mean(distances < self.overlap_radius))
    logger.info("%s: %d fragments, %d of %d pairs above %.0f%% overlap (cached in %s).", scene,
                 len(names), sum(v > self.min_overlap for v in overlaps.values()),
                 len(names) * (len(names) - 1) // 2, 100 * self.min_overlap, cache)
    files.write_json(cache, {"version": _OVERLAP_CACHE_VERSION, "scene": scene,
                             "overlap_radius": self.overlap_radius,
                             "overlaps": {f"{a}|{b}": v for (a, b), v in overlaps.items()}},
                     indent=1)
    return overlaps

  def describe(self) -> dict[str, Any]:
    return {"dataset": self.name, "root": str(self.root), "scenes": self.scenes,
            "min_overlap": self.min_overlap, "overlap_radius": self.overlap_radius,
            "num_pairs": len(self.pairs)}


def _default_cache_dir() -> pathlib.Path:
  home = os.environ.get("SPINNET_JAX_HOME") or "~/.cache/spinnet_jax"
  return pathlib.Path(home).expanduser() / "overlap"
