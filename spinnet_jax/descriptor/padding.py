"""The one padded-cloud convention: the data are the first `count` rows, copies of the first follow.

Clouds, keypoint sets and correspondence lists are padded to a few row counts so that one
compiled program serves inputs of many sizes (the neighbour search, training patches, the voxel
query, RANSAC, SC2-PCR). Everywhere in the package the padding looks the same (`pad_rows`): the
first `count` rows are the data and the rows after them repeat the first data row. Whatever
counts or selects rows leaves the padding out by position (`row_mask`, `word_mask`), never by where
it lies: a far-away coordinate is not used to mark padding, because a keypoint of a georeferenced
scan or a wild RANSAC hypothesis can reach any coordinate, a row index past the count it cannot.
A nearest-point search needs no mask at all: a copy of a data row changes no minimum (RANSAC's
scoring relies on that; a mask there made its hot loop several times slower on XLA:CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor.ball_query import WORD_BITS


def power_of_two_rows(num_rows: int, minimum: int) -> int:
  """Padded row count of `num_rows` rows: the next power of two, at least `minimum`."""
  return max(minimum, 1 << (max(num_rows, 1) - 1).bit_length())


def pad_rows(rows, size: int, dtype=None):
  """`rows` (N, ...) followed by copies of `rows[0]` up to `size` rows (zeros when N is 0).

  numpy in, numpy out; anything else (jax arrays, traced ones included) gives a jax array.
  Raises ValueError when `size` < N.
  """
  xp = np if isinstance(rows, np.ndarray) else jnp
  rows = xp.asarray(rows, dtype)
  num = rows.shape[0]
  if size < num:
    raise ValueError(f"pad_rows: size {size} is below the {num} rows it pads.")
  if size == num:
    return rows
  shape = (size - num,) + rows.shape[1:]
  fill = xp.broadcast_to(rows[:1], shape) if num else xp.zeros(shape, rows.dtype)
  return xp.concatenate([rows, fill])


def row_mask(size: int, count: jax.Array | int) -> jax.Array:
  """(size,) bool: True for the data rows (position < `count`), which may be traced."""
  return jnp.arange(size, dtype=jnp.int32) < count


def word_mask(size: int, count: jax.Array | int) -> jax.Array:
  """(size // 32,) uint32: bit b of word w is set iff row 32w + b is a data row.

  ANDed into `ball_query.pack_hits` words, it leaves the padding rows out of every ball.
  """
  if size % WORD_BITS:
    raise ValueError(f"word_mask: {size} rows is not a multiple of {WORD_BITS}.")
  bits = jnp.left_shift(jnp.uint32(1), jnp.arange(WORD_BITS, dtype=jnp.uint32))
  valid = row_mask(size, count).reshape(-1, WORD_BITS)
  return jnp.sum(jnp.where(valid, bits, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)
