"""Patch building: the n points around each keypoint that the spatial point transformer consumes.

docs/model.md section 1. Both published schemes reduce to one ordered selection: shuffle the cloud
once per call with a permutation drawn from the seed (`scan_order`, shared by `describe`,
`make_describe_fn`, evaluation and training), then keep the first n points inside the support
ball in that order. "index_order" (KITTI scripts, which `np.random.shuffle` the scan first) fills
rows beyond the hits with the keypoint. "random" (3DMatch/ETH scripts) takes a uniformly random
n-subset when there are m >= n neighbours, in uniformly random row order, as the published
`np.random.choice` does. With m < n it repeats every neighbour t = ceil((n - m) / m) times and
fills the remaining n - m t rows with neighbours drawn without replacement, the published counts;
one difference remains: the published builder lays the t copies out in its KD-tree's
(`query_radius`) order and draws the extra rows independently, while here the copies follow the
random scan order and the extra rows are the first n - m t of that same order. Row order matters
to the published model (an empty voxel carries row 0, the voxel query keeps its first hits in row
order), so sparse patches are not distributed exactly as the published ones; dense patches and all
KITTI patches are. In every scheme the last row is the keypoint. One permutation serves all
keypoints of a call, which keeps the selection a single bit-packed scan per keypoint; each
keypoint's subset is still uniform. The functions here are pure JAX (jit/vmap-able);
`spinnet_jax.api` adds the float64-precise centring for user-facing calls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import padding
from spinnet_jax.descriptor.ball_query import WORD_BITS, first_hits, pack_hits
from spinnet_jax.errors import InputError
from spinnet_jax.descriptor.presets import Preset

KEYPOINT_ROW = -1  # index meaning "the keypoint itself" in neighbour index arrays
# Clouds are padded to a multiple of this many rows, so that clouds of similar sizes share one
# compiled neighbour search (describe) or patch builder (training) instead of one per cloud.
CLOUD_BUCKET = 8192


def scan_order(num_points: int, preset: Preset, key: jax.Array | None) -> jax.Array:
  """The order in which the cloud is scanned: one permutation of its rows drawn from `key`.

  Every preset scans a shuffled cloud. The published KITTI scripts shuffle each scan once before
  their first-n ball query ("index_order"): without it a dense patch of a Velodyne file, which is
  stored in sweep order, would be a wedge of the first n points of the sweep, not a sample of the
  support ball. For "random" presets the permutation makes each patch a uniform subset.

  Args:
    num_points: N, the cloud's size.
    preset: unused beyond the error message; kept so callers need not know the sampling scheme.
    key: a JAX PRNG key (e.g. `jax.random.key(seed)`).

  Returns:
    (N,) int32 permutation of range(N).
  """
  if key is None:
    raise InputError(f"Preset {preset.name!r}: patches are cut from a shuffled cloud; pass a PRNG "
                     "key (jax.random.key(seed)).")
  return jax.random.permutation(key, num_points).astype(jnp.int32)


def _shuffle_rounds(size: int) -> int:
  """Sorting rounds `jax.random.permutation` uses for `size` rows (jax/_src/random: _shuffle)."""
  return int(np.ceil(3 * np.log(max(1, size)) / np.log(np.iinfo(np.uint32).max)))


def padded_scan_order(num_rows: int, num_valid: jax.Array | int, key: jax.Array) -> jax.Array:
  """`scan_order` of a cloud's first `num_valid` rows, for a cloud padded to `num_rows` rows.

  The first `num_valid` entries are `jax.random.permutation(key, num_valid)` (so a padded cloud
  gets the patches of the unpadded one), the padding rows after them. `num_valid` may be
  traced (one program for clouds of every size up to `num_rows`, e.g. under `jax.vmap`).

  `jax.random.permutation` sorts the rows by fresh random 32-bit keys, a number of rounds that
  grows with the size; the random keys of a row depend only on its position (JAX's default
  partitionable threefry), so the same rounds sorting by (is padding, key) reorder the valid
  rows exactly as the unpadded call does. `test_describe_traced.py` checks the equality, which
  rests on that algorithm of JAX's.
  """
  rows = jnp.arange(num_rows, dtype=jnp.int32)
  num_valid = jnp.asarray(num_valid, jnp.int32)
  orders = [rows]
  for _ in range(_shuffle_rounds(num_rows)):
    key, subkey = jax.random.split(key)
    bits = jax.random.bits(subkey, (num_rows,), jnp.uint32)
    _, _, shuffled = jax.lax.sort(((orders[-1] >= num_valid).astype(jnp.int32), bits, orders[-1]),
                                  num_keys=2, is_stable=True)
    orders.append(shuffled)
  # The unpadded call's number of rounds, from the sizes at which each round starts.
  rounds = sum((num_valid >= start).astype(jnp.int32) for start in _round_starts(num_rows))
  return jnp.stack(orders)[rounds]


def _round_starts(num_rows: int) -> list[int]:
  """For r = 1, 2, ...: the smallest size that `jax.random.permutation` sorts r rounds."""
  starts = []
  for r in range(1, _shuffle_rounds(num_rows) + 1):
    low, high = 1, num_rows
    while low < high:
      mid = (low + high) // 2
      low, high = (low, mid) if _shuffle_rounds(mid) >= r else (mid + 1, high)
    starts.append(low)
  return starts


def neighbour_rows(scanned: jax.Array, keypoints: jax.Array, preset: Preset,
                   num_points: jax.Array | int | None = None) -> tuple[jax.Array, jax.Array]:
  """Which scanned cloud rows make up each keypoint's patch.

  Args:
    scanned: (N', 3) float32 cloud rows in scan order, N' a multiple of 32 (`pad_cloud`).
    keypoints: (K, 3) float32 keypoints in the same frame.
    preset: patch size and sampling scheme.
    num_points: rows from this one on are padding and never selected (default: none are).

  Returns:
    rows: (K, n) int32 positions into `scanned`, `KEYPOINT_ROW` where the row is the keypoint
      (always the last row).
    counts: (K,) int32 number of cloud points strictly inside the support ball.
  """
  n = preset.points_per_patch
  # Which rows: integers, without a derivative (the gathers that use them carry the gradient).
  scanned, keypoints = jax.lax.stop_gradient(scanned), jax.lax.stop_gradient(keypoints)
  words = pack_hits(keypoints, scanned, preset.support_radius)
  if num_points is not None:
    words = words & padding.word_mask(scanned.shape[0], num_points)[None, :]
  hits, counts = first_hits(words, n)
  row = jnp.arange(n, dtype=jnp.int32)[None, :]
  m = counts[:, None]
  if preset.patch_sampling == "random":
    safe_m = jnp.maximum(m, 1)
    repeats = (n - 1) // safe_m  # = ceil((n - m) / m) for 0 < m < n
    tiled = repeats * safe_m
    source = jnp.where(row < tiled, row % safe_m, row - tiled)
    source = jnp.where(m >= n, row, source)
    rows = jnp.take_along_axis(hits, source, axis=1)
    rows = jnp.where(m > 0, rows, KEYPOINT_ROW)
  else:
    rows = jnp.where(row < m, hits, KEYPOINT_ROW)
  rows = rows.at[:, -1].set(KEYPOINT_ROW)
  return rows, counts


def pad_cloud(points: jax.Array, size: int | None = None) -> tuple[jax.Array, jax.Array]:
  """Pads the cloud to `size` rows (default: the next multiple of 32) as `padding.pad_rows` does.

  The package's one padding convention (`spinnet_jax.descriptor.padding`): the padding is marked
  by the returned count, never by a far-away coordinate that a keypoint could reach.

  Args:
    points: (N, 3) cloud rows.
    size: the padded row count, a multiple of 32 and at least N (bucketing a cloud's size lets
      one compiled program serve clouds of many sizes).

  Returns:
    padded: (size, 3) rows, the first N of them `points`.
    num_points: int32 scalar N, for `neighbour_rows(..., num_points=...)`.
  """
  num = points.shape[0]
  size = num + (-num) % WORD_BITS if size is None else size
  if size % WORD_BITS or size < num:
    raise ValueError(f"pad_cloud: size must be a multiple of {WORD_BITS} and at least {num}, "
                     f"got {size}.")
  padded = padding.pad_rows(points, size)
  return padded, jnp.asarray(num, jnp.int32)


def neighbour_indices(points: jax.Array, keypoints: jax.Array, preset: Preset, *,
                      key: jax.Array | None = None, seed: int = 0,
                      num_valid: jax.Array | int | None = None
                      ) -> tuple[jax.Array, jax.Array]:
  """Cloud row indices of every keypoint's patch, pure JAX.

  Args:
    points: (N, 3) cloud (float32 arithmetic is used for the radius test).
    keypoints: (K, 3) keypoints in the same frame.
    preset: patch size, radius and sampling scheme.
    key: PRNG key of the scan order (defaults to `jax.random.key(seed)`), every preset.
    seed: used when `key` is None.
    num_valid: only the first `num_valid` rows of `points` are the cloud, the rest padding
      (never selected); may be traced. The patches are those of `points[:num_valid]`.

  Returns:
    indices: (K, n) int32 rows of `points`, `KEYPOINT_ROW` (-1) where the row is the keypoint.
    counts: (K,) int32 neighbours strictly inside the support radius.
  """
  points = jnp.asarray(points, jnp.float32)
  keypoints = jnp.asarray(keypoints, jnp.float32)
  if key is None:
    key = jax.random.key(seed)
  if num_valid is None:
    order = scan_order(points.shape[0], preset, key)
    scanned, num_points = pad_cloud(points[order])
  else:
    order = padded_scan_order(points.shape[0], num_valid, key)
    scanned, _ = pad_cloud(points[order])
    num_points = jnp.asarray(num_valid, jnp.int32)
  rows, counts = neighbour_rows(scanned, keypoints, preset, num_points)
  return jnp.where(rows == KEYPOINT_ROW, KEYPOINT_ROW, order[jnp.maximum(rows, 0)]), counts


def extract_patches(points: jax.Array, keypoints: jax.Array, preset: Preset, *,
                    key: jax.Array | None = None, seed: int = 0,
                    num_valid: jax.Array | int | None = None
                    ) -> tuple[jax.Array, jax.Array]:
  """Centred float32 patches around keypoints, pure JAX (float32 arithmetic throughout).

  Arguments as for `neighbour_indices`.

  Returns:
    offsets: (K, n, 3) float32 points minus their keypoint (keypoint rows are exactly 0).
    counts: (K,) int32 neighbours inside the support radius.
  """
  points = jnp.asarray(points, jnp.float32)
  keypoints = jnp.asarray(keypoints, jnp.float32)
  indices, counts = neighbour_indices(points, keypoints, preset, key=key, seed=seed,
                                      num_valid=num_valid)
  gathered = points[jnp.maximum(indices, 0)] - keypoints[:, None, :]
  return jnp.where((indices == KEYPOINT_ROW)[..., None], 0.0, gathered), counts
