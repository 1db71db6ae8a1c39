"""Why the ball query keeps two first-hit algorithms: each one timed on both call sites' shapes.

`spinnet_jax.descriptor.ball_query` picks the first k set bits of bit-packed rows two ways:
`first_hits` (binary search over inclusive prefix counts, one gather per step) and
`first_hits_few_words` (each slot counts the words before its own, or one pass of selects for
rows of under 8 words). The package meets three shapes:
  * a block of the pruned voxel query (CPU): 640 voxel balls over a short candidate list (here 4
    words, 128 candidates), 30 slots;
  * the dense voxel query (GPU): all 28,800 balls of a 3dmatch patch over its 2,048 points (64
    words), 30 slots;
  * the patch query: 256 keypoints over a 16,384-point cloud bucket (512 words), 2,048 slots.
Both functions run on random words of a realistic density for each shape; the results are checked
to agree (on the slots below each row's count), and each is timed, best of --repeats, with the load
average.

Run:  python benchmarks/descriptor/first_hits.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import ball_query

# (name, rows, words per row, slots, share of set bits)
SHAPES = (("pruned block", 640, 4, 30, 0.10), ("dense voxel", 28800, 64, 30, 0.01),
          ("patch query", 256, 512, 2048, 0.15))


def _words(rows: int, num_words: int, density: float, seed: int = 0) -> jax.Array:
  bits = np.random.default_rng(seed).random((rows, num_words, 32)) < density
  weights = (np.uint64(1) << np.arange(32, dtype=np.uint64)).astype(np.uint64)
  return jnp.asarray((bits * weights).sum(axis=-1).astype(np.uint32))


def _best(fn, words, repeats: int) -> float:
  jax.block_until_ready(fn(words))
  best = float("inf")
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(words))
    best = min(best, time.perf_counter() - start)
  return best


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  print(f"backend {jax.default_backend()}, load average {os.getloadavg()[0]:.1f}")
  print(f"{'shape':<12} {'rows x words':>13} {'slots':>6} {'first_hits':>12} "
        f"{'first_hits_few_words':>21}")
  for name, rows, num_words, k, density in SHAPES:
    words = _words(rows, num_words, density)
    search = jax.jit(lambda w, k=k: ball_query.first_hits(w, k))
    counting = jax.jit(lambda w, k=k: ball_query.first_hits_few_words(w, k))
    (a, counts), (b, counts_b) = search(words), counting(words)
    valid = jnp.arange(k)[None, :] < counts[:, None]
    if not (bool(jnp.all(counts == counts_b)) and bool(jnp.all(jnp.where(valid, a == b, True)))):
      raise SystemExit(f"{name}: the two algorithms disagree")
    t_search, t_counting = _best(search, words, args.repeats), _best(counting, words, args.repeats)
    print(f"{name:<12} {f'{rows} x {num_words}':>13} {k:>6} {1e3 * t_search:>9.1f} ms "
          f"{1e3 * t_counting:>18.1f} ms")
  print(f"load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
