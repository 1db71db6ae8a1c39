"""Which (pair, anchor) slots each training batch holds, as the published trainer draws them.

The official trainers (`ThreeDMatch/Train/dataset.py`, `KITTI/Train/dataset.py`) read patches
pre-generated offline: `anchors_per_pair` anchor/positive patches for every training pair (20 in
the paper), stored in files of `pool_pairs` consecutive pairs (the released 3DMatch files hold
40,000 patches, i.e. 2000 pairs). The data set loads one file at a time, shuffles it
(`random.shuffle`, training only) and serves batches of consecutive patches; when fewer than a
batch remain, the leftovers join the next file before it is shuffled; after the last file it
starts again from the first, dropping the leftovers. The stream runs on across epochs, and an
epoch is `num_pairs * anchors_per_pair // batch_size` batches. So a training batch of 76 spans
about 75 different pairs, and a validation batch (no shuffle) 4 or 5. `PoolSchedule` reproduces
that stream as a pure function of (seed, step): slot `pair * anchors_per_pair + j` is anchor j of
pair `pair`, and the shuffles are seeded instead of global.
"""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np

from spinnet_jax.errors import InputError


class PoolSchedule:
  """The published batch stream over `num_pairs` pairs, as global slot ids per batch.

  Args:
    num_pairs: training pairs, in data-set order (the offline files keep that order).
    anchors_per_pair: patches per pair (published: 20).
    pool_pairs: pairs per pre-generated file (published 3DMatch: 2000); give it or `file_sizes`.
    batch_size: patches per batch.
    shuffle: shuffle each file (training) or not (validation).
    seed: seeds the shuffles.
    file_sizes: pairs per file, when the files are not all `pool_pairs` long (the released
      patch files, read with `anchors_per_pair=1`: one slot per stored patch); they must add up
      to `num_pairs`. `locate` maps slots to (file, slot within the file).
  """

  def __init__(self, num_pairs: int, *, anchors_per_pair: int, batch_size: int, shuffle: bool,
               seed: int, pool_pairs: int | None = None, file_sizes: Sequence[int] | None = None):
    if (pool_pairs is None) == (file_sizes is None):
      raise InputError("PoolSchedule takes pool_pairs (equal files) or file_sizes, one of them.")
    if file_sizes is not None:
      pool_pairs = max(int(n) for n in file_sizes) if len(file_sizes) else 0
    if num_pairs < 1 or anchors_per_pair < 1 or pool_pairs < 1 or batch_size < 1:
      raise InputError(f"PoolSchedule needs positive sizes, got num_pairs={num_pairs}, "
                       f"anchors_per_pair={anchors_per_pair}, pool_pairs={pool_pairs}, "
                       f"batch_size={batch_size}.")
    if num_pairs * anchors_per_pair < batch_size:
      raise InputError(f"{num_pairs} pairs x {anchors_per_pair} anchors hold fewer patches than "
                       f"one batch of {batch_size}; lower batch_size or raise anchors_per_pair.")
    self.num_pairs, self.anchors_per_pair = num_pairs, anchors_per_pair
    self.pool_pairs, self.batch_size = pool_pairs, batch_size
    self.shuffle, self.seed = shuffle, seed
    if file_sizes is None:
      bounds = list(range(0, num_pairs, pool_pairs)) + [num_pairs]
    else:
      if any(int(n) < 1 for n in file_sizes) or sum(int(n) for n in file_sizes) != num_pairs:
        raise InputError(f"file_sizes {list(file_sizes)[:8]}... must be positive and add up to "
                         f"num_pairs={num_pairs}.")
      bounds = [0] + np.cumsum([int(n) for n in file_sizes]).tolist()
    self._bounds = bounds
    self.num_files = len(bounds) - 1
    self.steps_per_epoch = num_pairs * anchors_per_pair // batch_size
    # Batches per file within one cycle over the files (leftovers carry to the next file).
    self._file_batches, leftover = [], 0
    for f in range(self.num_files):
      size = leftover + self._file_slots(f).size
      self._file_batches.append(size // batch_size)
      leftover = size % batch_size
    self._cycle_batches = sum(self._file_batches)
    if self._cycle_batches == 0:
      raise InputError("No file holds a whole batch; raise pool_pairs.")
    self._first_batch = np.cumsum([0] + self._file_batches)

  def locate(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(file, slot within that file) of each slot."""
    starts = np.asarray(self._bounds) * self.anchors_per_pair
    files = np.searchsorted(starts, slots, side="right") - 1
    return files, slots - starts[files]

  def _file_slots(self, f: int) -> np.ndarray:
    first, last = self._bounds[f], self._bounds[f + 1]
    return np.arange(first * self.anchors_per_pair, last * self.anchors_per_pair)

  @functools.lru_cache(maxsize=4)
  def _pool(self, cycle: int, f: int) -> np.ndarray:
    """The slots of file f in `cycle` after its shuffle, its leftovers from file f - 1 included."""
    slots = self._file_slots(f)
    if f > 0:
      previous = self._pool(cycle, f - 1)
      kept = self._file_batches[f - 1] * self.batch_size
      slots = np.concatenate([slots, previous[kept:]])  # the leftovers join the new file
    if self.shuffle:
      slots = np.random.default_rng([self.seed, cycle, f]).permutation(slots)
    return slots

  def slots(self, step: int) -> np.ndarray:
    """(batch_size,) global slot ids of batch `step`."""
    cycle, index = divmod(int(step), self._cycle_batches)
    f = int(np.searchsorted(self._first_batch, index, side="right") - 1)
    start = (index - self._first_batch[f]) * self.batch_size
    return self._pool(cycle, f)[start:start + self.batch_size]

  def pairs_of_step(self, step: int) -> list[int]:
    """The distinct pairs batch `step` draws from, in first-use order."""
    pairs = self.slots(step) // self.anchors_per_pair
    return [int(p) for p in dict.fromkeys(pairs.tolist())]
