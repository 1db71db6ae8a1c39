"""Fixed-shape batches for the eager `describe` path: each compiled program serves many calls.

The scan order and the neighbour search run on clouds padded to a few row counts (`cloud_rows`),
the search on chunks of `_SEARCH_CHUNK` keypoints; the network runs on batches of `network_batch`
patches, the last one padded. The steps between them (the gather into scan order, the padding) are
numpy. So a program is compiled once per shape bucket, never per cloud size or call
(docs/speed.md).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import compilation
from spinnet_jax.descriptor import device_memory
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import patches as patches_lib
from spinnet_jax.descriptor.presets import Preset


# Peak memory per patch of the jitted pipeline is ~30 MB (3dmatch grid); this default keeps a
# chunk within a few hundred MB on CPU. Accelerators get what their memory holds
# (`device_memory.network_batch_size`).
DEFAULT_CPU_BATCH = 8


# Keypoints whose neighbour search runs at once (bit masks of N/8 bytes each).
_SEARCH_CHUNK = 256


def default_batch_size(model: model_lib.SpinNetModel, precision: str) -> int:
  """8 on CPU; on accelerators what the device's memory holds (`device_memory`)."""
  if jax.default_backend() == "cpu":
    return DEFAULT_CPU_BATCH
  return device_memory.network_batch_size(model, precision)


def _round_up(value: int, multiple: int) -> int:
  return -(-value // multiple) * multiple


def network_batch(total: int, batch_size: int, num_devices: int = 1) -> int:
  """Patches per network call for `total` patches: one compiled shape serves every chunk.

  A call with more patches than `batch_size` runs full batches, its last one padded; a smaller
  call pads only to the next power of two, so 24 patches at batch_size=300 run as 32 (a few
  compiled sizes in all, not one per count). Sizes are multiples of the device count.
  """
  full = _round_up(batch_size, num_devices)
  if total >= batch_size:
    return full
  return min(full, _round_up(1 << max(total - 1, 0).bit_length(), num_devices))


def cloud_rows(num_points: int) -> int:
  """Padded row count of a cloud for the neighbour search (a few compiled sizes in all)."""
  if num_points <= patches_lib.CLOUD_BUCKET:
    return max(32, 1 << (num_points - 1).bit_length())
  return _round_up(num_points, patches_lib.CLOUD_BUCKET)


def run_network(model: model_lib.SpinNetModel, offsets_of: Callable[[int, int], np.ndarray],
                 keypoints: np.ndarray, batch_size: int, progress,
                 precision: compilation.Precision) -> np.ndarray:
  """Raw descriptors of `keypoints.shape[0]` centred patches, in batches of one compiled shape.

  `offsets_of(start, stop)` gives the (stop - start, n, 3) float32 offsets of those patches, so
  only one batch of patches is held at a time.
  """
  total = keypoints.shape[0]
  batch = network_batch(total, batch_size, len(jax.local_devices()))
  out = np.empty((total, 32), np.float32)
  for start in range(0, total, batch):
    stop = min(start + batch, total)
    chunk_offsets, chunk_keypoints = offsets_of(start, stop), keypoints[start:stop]
    if stop - start < batch:  # pad the last chunk so its shape, and the program, stay fixed
      pad = batch - (stop - start)
      chunk_offsets = np.concatenate([chunk_offsets, np.repeat(chunk_offsets[:1], pad, 0)])
      chunk_keypoints = np.concatenate([chunk_keypoints, np.repeat(chunk_keypoints[:1], pad, 0)])
    out[start:stop] = np.asarray(model.describe_offsets(chunk_offsets, chunk_keypoints,
                                                        precision=precision))[:stop - start]
    progress.update(stop - start)
  return out


_ORDERS: dict[int, compilation.Program] = {}


def scan_order(num_points: int, key: jax.Array) -> np.ndarray:
  """`patches.scan_order(num_points, ..., key)`, from one program per cloud bucket.

  `jax.random.permutation(key, N)` called eagerly compiles its sort for each N (0.3-0.7 s on the
  2-core EPYC VM), so every cloud of a new size paid for it. `patches.padded_scan_order` over the
  bucket's `cloud_rows(N)` rows gives the same permutation in its first N entries, with N an
  input (tests/package/test_describe_traced.py, tests/package/test_api.py).
  """
  rows = cloud_rows(num_points)
  if rows not in _ORDERS:
    _ORDERS[rows] = compilation.Program(
        functools.partial(patches_lib.padded_scan_order, rows), f"the scan order ({rows} rows)")
  return np.asarray(_ORDERS[rows](jnp.asarray(num_points, jnp.int32), key))[:num_points]


_SEARCHES: dict = {}


def neighbour_search(preset: Preset) -> compilation.Program:
  """`(scanned, num_points, keypoints) -> (rows, counts)`, one program per preset and shape."""
  if preset not in _SEARCHES:
    _SEARCHES[preset] = compilation.Program(
        lambda scanned, num, k: patches_lib.neighbour_rows(scanned, k, preset, num),
        f"the neighbour search ({preset.name} preset)")
  return _SEARCHES[preset]


def neighbours(cloud32: np.ndarray, order: np.ndarray, local: np.ndarray, preset: Preset
                ) -> tuple[np.ndarray, np.ndarray]:
  """Cloud row indices (K, n) of every keypoint's patch (-1: the keypoint) and counts (K,).

  `cloud32` (N, 3) float32 and `order` (N,) are numpy: gathering and padding them on the host
  compiles nothing, where the same on jax arrays compiled a gather and a pad per cloud size.
  """
  num = local.shape[0]
  scanned, num_points = patches_lib.pad_cloud(np.asarray(cloud32, np.float32)[order],
                                              cloud_rows(order.shape[0]))
  search = neighbour_search(preset)
  chunk = min(_SEARCH_CHUNK, 1 << max(num - 1, 0).bit_length())
  indices = np.empty((num, preset.points_per_patch), np.int32)
  counts = np.empty(num, np.int32)
  for start in range(0, num, chunk):
    stop = min(start + chunk, num)
    queries = local[start:stop]
    if stop - start < chunk:
      queries = np.concatenate([queries, np.repeat(queries[:1], chunk - (stop - start), 0)])
    rows, found = search(scanned, num_points, queries)
    rows, found = np.asarray(rows)[:stop - start], np.asarray(found)[:stop - start]
    indices[start:stop] = np.where(rows == patches_lib.KEYPOINT_ROW, -1,
                                   order[np.maximum(rows, 0)])
    counts[start:stop] = found
  return indices, counts
