"""Bit-packed ball queries: which points lie in which balls, and the first k of them in row order.

The published model's ball queries (the patch around a keypoint, the points of each voxel ball)
keep the first k points inside a ball in the order the points are stored, not the k nearest: the
released weights were trained with that choice, so it is reproduced exactly. `pack_hits` tests
every (ball, point) pair with the published float32 arithmetic and packs the answers 32 to a
word; the first-hit functions then pick the first k set bits of each row.

Two first-hit algorithms, because the package meets rows of very different lengths
(`python benchmarks/descriptor/first_hits.py` times both on each shape, on CPU):
  * `first_hits`: a binary search over the row's prefix counts, one gather per step. The patch
    query uses it: rows of hundreds of words and 2,048 slots per keypoint, where the other one's
    work (words x slots per row) is far larger.
  * `first_hits_few_words`: each slot counts the words before its own (one pass of selects for
    rows under `GATHER_WORDS` words), which XLA:CPU vectorises. The voxel queries use it: on the
    pruned query's short candidate lists, the CPU's hot path, it is the faster of the two.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

WORD_BITS = 32
# From this many words per row on, `first_hits_few_words` locates each slot's word by counting and
# gathering it: below it, an unrolled select pass over the words is cheaper; above it, that pass
# grows with the row (and with it the compile time).
GATHER_WORDS = 8


def pack_hits(queries: jax.Array, points: jax.Array, radius: float) -> jax.Array:
  """Bit-packed membership: bit b of word w of row q is set iff point 32w+b is inside ball q.

  A point is inside iff ((dx^2 + dy^2) + dz^2) < radius^2 (strictly), each operation rounded to
  float32 as in the published CPU/CUDA kernels, so ball membership is reproduced exactly. Packing
  32 tests into one word keeps memory at n/8 bytes per query instead of n booleans.

  Args:
    queries: (q, 3) float32 ball centres.
    points: (n, 3) float32 points, scanned in row order; n must be a multiple of 32.
    radius: ball radius.

  Returns:
    (q, n // 32) uint32 words.
  """
  n = points.shape[0]
  if n % WORD_BITS:
    raise ValueError(f"pack_hits needs a multiple of {WORD_BITS} points, got {n}.")
  r2 = np.float32(radius) * np.float32(radius)
  p = points.reshape(1, n // WORD_BITS, WORD_BITS, 3)
  q = queries[:, None, None, :]
  d = q - p
  # max(., 0) is a no-op on a square, but it stands between each multiply and the following add,
  # so the compiler cannot contract them into a fused multiply-add (which rounds once instead of
  # twice and moves points across ball boundaries).
  sq = jnp.maximum(d * d, 0.0)
  d2 = (sq[..., 0] + sq[..., 1]) + sq[..., 2]
  bits = jnp.left_shift(jnp.uint32(1), jnp.arange(WORD_BITS, dtype=jnp.uint32))
  return jnp.sum(jnp.where(d2 < r2, bits, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def first_hits(words: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
  """The indices of the first `k` set bits of each row, in index order.

  This is an ordered selection, not a nearest-neighbour search: the published ball query keeps
  the first k hits in row order, and the released weights were trained with exactly that choice.

  Args:
    words: (q, w) uint32 bit-packed membership from `pack_hits`.
    k: slots per row.

  Returns:
    indices: (q, k) int32, index of the s-th hit (0 where there is none).
    counts: (q,) int32, number of hits of the row (not capped at k).
  """
  num_words = words.shape[1]
  counts_per_word = jax.lax.population_count(words).astype(jnp.int32)
  cumulative = jnp.cumsum(counts_per_word, axis=1)  # inclusive prefix counts
  counts = cumulative[:, -1]
  slot = jnp.arange(k, dtype=jnp.int32)[None, :]
  # Binary search for the word holding hit `slot`: the number of words whose inclusive count is
  # <= slot. Unrolled over the static word count; each step is one gather per (row, slot).
  word = jnp.zeros((words.shape[0], k), jnp.int32)
  step = 1 << max(num_words - 1, 0).bit_length()
  while step:
    probe = jnp.minimum(word + step - 1, num_words - 1)
    below = (jnp.take_along_axis(cumulative, probe, axis=1) <= slot) & (word + step <= num_words)
    word = jnp.where(below, word + step, word)
    step //= 2
  word = jnp.minimum(word, num_words - 1)
  before = jnp.take_along_axis(cumulative - counts_per_word, word, axis=1)
  rank = slot - before  # which set bit inside the word
  bits = jnp.take_along_axis(words, word, axis=1)
  position = _select_bit(bits, rank)
  indices = word * WORD_BITS + position
  return jnp.where(slot < counts[:, None], indices, 0), counts


def first_hits_few_words(words: jax.Array, k: int, slot_major: bool = False
                         ) -> tuple[jax.Array, jax.Array]:
  """`first_hits` for short rows and few slots (the pruned voxel query), with at most two gathers.

  Slot s of a row lies in the word whose exclusive and inclusive prefix counts bracket s. For
  rows of fewer than `GATHER_WORDS` words one pass over the words finds it for every slot at
  once with selects, which XLA:CPU vectorises; for longer rows each slot counts the words before
  its own and gathers that word. Its work grows with words x slots per row, so long rows with
  many slots belong to `first_hits` (see the module docstring).
  Same results as `first_hits`, except that slots past a row's count are unspecified (callers
  mask them with the returned counts). `slot_major=True` returns the indices as (k, q), the
  layout they are computed in, so that a caller looping over many blocks of rows can transpose
  them once after the loop.
  """
  num_rows, num_words = words.shape
  words_t = words.T  # (w, q): the rows run along the vectorised axis
  per_word = jax.lax.population_count(words_t).astype(jnp.int32)
  # Not jnp.cumsum: XLA:CPU runs that as a reduce-window of quadratic cost in scalar code; the
  # log-depth scan is a few vectorised adds.
  inclusive = jax.lax.associative_scan(jnp.add, per_word, axis=0)
  exclusive = inclusive - per_word
  slot = jnp.arange(k, dtype=jnp.int32)[:, None]
  if num_words >= GATHER_WORDS:
    # Many words: count the words before each slot's (one compare and add per word and slot)
    # and fetch its word and prefix with two gathers, instead of three selects per word and slot.
    word = jnp.sum((inclusive[:, None, :] <= slot[None]).astype(jnp.int32), axis=0)
    word = jnp.minimum(word, num_words - 1)
    bits = jnp.take_along_axis(words_t, word, axis=0, mode="promise_in_bounds")
    before = jnp.take_along_axis(exclusive, word, axis=0, mode="promise_in_bounds")
  else:
    word = jnp.zeros((k, num_rows), jnp.int32)
    bits = jnp.zeros((k, num_rows), jnp.uint32)
    before = jnp.zeros((k, num_rows), jnp.int32)
    for w in range(num_words):
      here = (exclusive[w][None] <= slot) & (slot < inclusive[w][None])
      word = jnp.where(here, w, word)
      bits = jnp.where(here, words_t[w][None], bits)
      before = jnp.where(here, exclusive[w][None], before)
  indices = word * WORD_BITS + _select_bit(bits, slot - before)
  return (indices if slot_major else indices.T), inclusive[-1]


def _select_bit(bits: jax.Array, rank: jax.Array) -> jax.Array:
  """Position of the rank-th (0-based) set bit of each 32-bit word, by halving: 5 popcounts."""
  position = jnp.zeros_like(rank)
  width = WORD_BITS // 2
  while width:
    low_mask = jnp.uint32((1 << width) - 1)
    low = jax.lax.population_count(jnp.right_shift(bits, position.astype(jnp.uint32)) &
                                   low_mask).astype(jnp.int32)
    go_high = rank >= low
    rank = jnp.where(go_high, rank - low, rank)
    position = jnp.where(go_high, position + width, position)
    width //= 2
  return position
