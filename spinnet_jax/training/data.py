"""Training batches from a list of pairs with ground truth: anchors, patches, prefetch.

A training set is a list of `FragmentPair`s with ground truth (x_target = T x_source): for 3DMatch
from the raw fragment layout (`spinnet_jax.training.fragments`, every pair above 30 % overlap),
for KITTI the odometry layout and its pairs 10 m apart. Anchors are drawn from the overlap of
the source fragment, their positives at the ground-truth corresponding point of the target
fragment, which is rotated about its origin by a random rotation (SO(3); KITTI: about Z). Batches
come in two modes: "pool", the published trainer's (fixed anchors per pair, shuffled pools of
pairs, so a batch spans about as many pairs as it has rows; `spinnet_jax.training.pool`), and
"pairs" (`pairs_per_batch` pairs per batch, B / pairs_per_batch anchors each, fresh draws every
time: far fewer fragment loads per batch when streaming from raw fragments). Patches are built as
docs/model.md section 1 says. A batch is a pure function of (seed, step), which makes
resuming exact.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import queue
import threading
from typing import Any, Callable, Iterator

import jax
import numpy as np
import open3d as o3d

from spinnet_jax.descriptor import batching
from spinnet_jax.descriptor import padding
from spinnet_jax.descriptor import patches as patches_lib
from spinnet_jax.descriptor import presets
from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset, random_rotation
from spinnet_jax.errors import InputError
from spinnet_jax.training import pool as pool_lib

Batch = dict[str, np.ndarray]


def pairs_manifest(dataset: RegistrationDataset) -> dict[str, Any]:
  """What a checkpoint records about its training or validation pairs."""
  listing = [f"{p.name}:{p.overlap if p.overlap is None else round(p.overlap, 4)}"
             for p in dataset.pairs]
  info = dataset.describe() if hasattr(dataset, "describe") else {"dataset": dataset.name}
  info.update(num_pairs=len(dataset.pairs),
              pairs_sha256=hashlib.sha256("\n".join(listing).encode()).hexdigest())
  return info


@functools.partial(jax.jit, static_argnames=("preset",))
def _patch_offsets(padded_points, num_points, keypoints, key, preset):
  return patches_lib.extract_patches(padded_points, keypoints, preset, key=key,
                                     num_valid=num_points)[0]


def build_patches(points: np.ndarray, keypoints: np.ndarray, preset: presets.Preset,
                  seed: int) -> np.ndarray:
  """(K, n, 3) float32 offsets of the patches around `keypoints` (docs/model.md section 1).

  The patches `describe` cuts with the key `jax.random.key(seed)`, row for row: the cloud is
  padded as the package pads (`spinnet_jax.descriptor.padding`: rows past its count) to the
  row counts describe's neighbour search uses (`batching.cloud_rows`), so that clouds of similar
  size share one compiled program, and it is scanned in the order of its unpadded rows.
  """
  num = len(points)
  padded = padding.pad_rows(np.asarray(points, np.float32), batching.cloud_rows(num))
  return np.asarray(_patch_offsets(padded, np.int32(num), keypoints.astype(np.float32),
                                   jax.random.key(seed), preset))


class _Fragment:
  """A loaded fragment: float64 points and a KD-tree for ground-truth correspondences."""

  def __init__(self, points: np.ndarray):
    self.points = points
    self.tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(points)))

  def nearest(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index and distance of each query's nearest point."""
    index = np.empty(len(queries), np.int64)
    distance = np.empty(len(queries))
    for i, q in enumerate(queries):
      _, idx, sq = self.tree.search_knn_vector_3d(q, 1)
      index[i], distance[i] = idx[0], np.sqrt(sq[0])
    return index, distance


class PatchBatches:
  """Deterministic batches of (anchor, positive) patches: `batch(step)` is a function of the step.

  Args:
    dataset: pairs with ground truth and `load_points`.
    preset: the patch geometry (radius R, points per patch, patch sampling rule).
    batch_size: B anchor/positive pairs per batch.
    pairs_per_batch: "pairs" mode: fragment pairs one batch draws from (B is split evenly over
      them).
    seed: the data seed; in "pairs" mode batch `step` of epoch e uses a permutation of the pairs
      seeded by (seed, e) and anchor draws seeded by (seed, step).
    rotation: 'so3' (3DMatch), 'z' (KITTI, about the vertical axis) or 'none'.
    positive_radius: the largest distance from the transformed anchor to its positive.
    cache_fragments: loaded fragments kept in memory (least recently used are dropped).
    anchors_per_pair: > 0 selects "pool" mode, the published trainer's batches
      (`spinnet_jax.training.pool`): every pair has this many fixed anchors (published: 20),
      with a fixed rotation and fixed patches, and batches take B of the (pair, anchor) slots of
      a shuffled pool of `pool_pairs` pairs, so one batch spans about B pairs.
    pool_pairs: pairs per pool (the published 3DMatch files hold 2000).
    shuffle: shuffle the pools (the published trainer shuffles training, not validation).
  """

  def __init__(self, dataset: RegistrationDataset, preset: presets.Preset, *, batch_size: int,
               pairs_per_batch: int, seed: int, rotation: str = "so3",
               positive_radius: float = 0.03, cache_fragments: int = 64,
               anchors_per_pair: int = 0, pool_pairs: int = 2000, shuffle: bool = True):
    if not dataset.pairs:
      raise InputError(f"{dataset.name}: no fragment pairs to train on.")
    if batch_size < 2 or not 1 <= pairs_per_batch <= batch_size:
      raise InputError(f"batch_size ({batch_size}) must be >= 2 and pairs_per_batch "
                       f"({pairs_per_batch}) between 1 and batch_size.")
    if rotation not in ("so3", "z", "none"):
      raise InputError(f"rotation must be 'so3', 'z' or 'none', got {rotation!r}.")
    self.dataset, self.preset = dataset, preset
    self.batch_size, self.pairs_per_batch = batch_size, pairs_per_batch
    self.seed, self.rotation, self.positive_radius = seed, rotation, positive_radius
    self.steps_per_epoch = -(-len(dataset.pairs) // pairs_per_batch)
    self.pool = None
    if anchors_per_pair > 0:
      self.pool = pool_lib.PoolSchedule(len(dataset.pairs), anchors_per_pair=anchors_per_pair,
                                        pool_pairs=pool_pairs, batch_size=batch_size,
                                        shuffle=shuffle, seed=seed)
      self.steps_per_epoch = self.pool.steps_per_epoch
    self._cache: collections.OrderedDict = collections.OrderedDict()
    self._cache_size = cache_fragments
    self._lock = threading.Lock()

  def fragment(self, key) -> _Fragment:
    with self._lock:
      if key in self._cache:
        self._cache.move_to_end(key)
        return self._cache[key]
    try:
      fragment = _Fragment(self.dataset.load_points(key))
    except (OSError, ValueError) as e:
      raise type(e)(f"Could not load training fragment {key[0]}/{key[1]}: {e}") from e
    with self._lock:
      self._cache[key] = fragment
      while len(self._cache) > self._cache_size:
        self._cache.popitem(last=False)
    return fragment

  def pairs_of_step(self, step: int) -> list[int]:
    """Indices of the pairs batch `step` draws from ("pairs" mode: each pair once per epoch)."""
    if self.pool is not None:
      return self.pool.pairs_of_step(step)
    epoch, index = divmod(step, self.steps_per_epoch)
    order = np.random.default_rng([self.seed, epoch]).permutation(len(self.dataset.pairs))
    order = np.concatenate([order, order])  # the last batch of an epoch wraps around
    start = index * self.pairs_per_batch
    return [int(i) for i in order[start:start + self.pairs_per_batch]]

  def _rotation(self, rng: np.random.Generator) -> np.ndarray:
    if self.rotation == "none":
      return np.eye(3)
    if self.rotation == "z":
      angle = rng.uniform(0, 2 * np.pi)
      c, s = np.cos(angle), np.sin(angle)
      return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return random_rotation(int(rng.integers(2**31)))

  def _correspondences(self, pair: FragmentPair, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """`count` distinct anchors of the source with their ground-truth points in the target.

    The source points are visited in one random order, 4 x `count` at a time (> 30 % overlap:
    the first chunk almost always suffices), so no point is drawn twice: a repeated anchor would
    be its own twin's hardest negative in the batch-hard loss.
    """
    source, target = self.fragment(pair.source_key), self.fragment(pair.target_key)
    order = rng.permutation(len(source.points))
    anchors, positives, found = [], [], 0
    for start in range(0, len(order), 4 * count):
      draw = order[start:start + 4 * count]
      moved = source.points[draw] @ pair.transform[:3, :3].T + pair.transform[:3, 3]
      index, distance = target.nearest(moved)
      hit = distance < self.positive_radius
      anchors.append(source.points[draw[hit]])
      positives.append(target.points[index[hit]])
      found += int(hit.sum())
      if found >= count:
        break
    if found < count:
      raise InputError(f"Pair {pair.name}: only {found} source points have a target point within "
                       f"{self.positive_radius} m under the ground truth, fewer than the {count} "
                       "distinct anchors a batch takes from it; check its transform, or raise "
                       "--config.data.positive_radius or --config.data.min_overlap.")
    anchors, positives = np.concatenate(anchors), np.concatenate(positives)
    take = rng.choice(len(anchors), size=count, replace=False)
    return anchors[take], positives[take]

  def batch(self, step: int, rows: slice = slice(None)) -> Batch:
    """Batch `step`: float32 'anchor_offsets'/'positive_offsets' (B, n, 3), '*_keypoints' (B, 3).

    Args:
      step: the global training step.
      rows: the rows of the global batch to build (one host's share in multi-host training).
    """
    if self.pool is not None:
      return self._pool_batch(step, rows)
    rng = np.random.default_rng([self.seed, 1 << 20, step])
    counts = np.full(self.pairs_per_batch, self.batch_size // self.pairs_per_batch)
    counts[:self.batch_size % self.pairs_per_batch] += 1
    wanted = np.zeros(self.batch_size, bool)
    wanted[rows] = True
    parts = collections.defaultdict(list)
    first = 0
    for pair_index, count in zip(self.pairs_of_step(step), counts):
      pair = self.dataset.pairs[pair_index]
      pair_seed = int(rng.integers(2**31))
      local = wanted[first:first + count]
      first += count
      if not local.any():
        continue
      pair_rng = np.random.default_rng(pair_seed)
      anchors, positives = self._correspondences(pair, int(count), pair_rng)
      rotation = self._rotation(pair_rng)
      target = self.fragment(pair.target_key).points @ rotation.T
      anchors, positives = anchors[local], positives[local] @ rotation.T
      parts["anchor_offsets"].append(build_patches(
          self.fragment(pair.source_key).points, anchors, self.preset, pair_seed))
      parts["positive_offsets"].append(build_patches(target, positives, self.preset,
                                                     pair_seed + 1))
      parts["anchor_keypoints"].append(anchors.astype(np.float32))
      parts["positive_keypoints"].append(positives.astype(np.float32))
    return {name: np.concatenate(values) for name, values in parts.items()}


  def _pool_batch(self, step: int, rows: slice) -> Batch:
    """A "pool" mode batch: rows in the shuffled slot order, each pair's anchors fixed."""
    slots = self.pool.slots(step)[rows]
    pair_of, anchor_of = np.divmod(slots, self.pool.anchors_per_pair)
    out = {name: [None] * len(slots) for name in
           ("anchor_offsets", "positive_offsets", "anchor_keypoints", "positive_keypoints")}
    for pair_index in dict.fromkeys(pair_of.tolist()):
      where = np.flatnonzero(pair_of == pair_index)
      pair = self.dataset.pairs[pair_index]
      # Everything about a pair is seeded by the pair alone: its anchors, rotation and patches
      # are the same whenever it is drawn, like the published pre-generated patch files.
      pair_seed = int(np.random.default_rng([self.seed, 1 << 21, pair_index]).integers(2**31))
      pair_rng = np.random.default_rng(pair_seed)
      anchors, positives = self._correspondences(pair, self.pool.anchors_per_pair, pair_rng)
      rotation = self._rotation(pair_rng)
      take = anchor_of[where]
      anchors, positives = anchors[take], positives[take] @ rotation.T
      target = self.fragment(pair.target_key).points @ rotation.T
      parts = {"anchor_offsets": build_patches(self.fragment(pair.source_key).points, anchors,
                                               self.preset, pair_seed),
               "positive_offsets": build_patches(target, positives, self.preset, pair_seed + 1),
               "anchor_keypoints": anchors.astype(np.float32),
               "positive_keypoints": positives.astype(np.float32)}
      for name, values in parts.items():
        for row, value in zip(where, values):
          out[name][row] = value
    return {name: np.stack(values) for name, values in out.items()}


class Prefetcher:
  """Builds `make(step)` for steps [start, stop) on a background thread, `depth` batches ahead.

  Iterating yields (step, batch) in order; an exception in the producer is raised in the consumer.
  """

  def __init__(self, make: Callable[[int], Batch], start: int, stop: int, depth: int = 2):
    self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, args=(make, start, stop), daemon=True,
                                    name="spinnet-prefetch")
    self._thread.start()

  def _run(self, make, start, stop):
    try:
      for step in range(start, stop):
        item = (step, make(step))
        while not self._stop.is_set():
          try:
            self._queue.put(item, timeout=0.1)
            break
          except queue.Full:
            continue
        if self._stop.is_set():
          return
    except BaseException as e:  # pylint: disable=broad-except
      self._queue.put(("error", e))
      return
    self._queue.put(("done", None))

  def __iter__(self) -> Iterator[tuple[int, Batch]]:
    while True:
      step, item = self._queue.get()
      if step == "done":
        return
      if step == "error":
        raise item
      yield step, item

  def close(self) -> None:
    self._stop.set()
    self._thread.join(timeout=5)
