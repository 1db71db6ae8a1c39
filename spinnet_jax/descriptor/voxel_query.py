"""Which points of an aligned patch fall in which voxel of the spherical grid
(docs/model.md, section 1).

The grid's J x K x L voxels (radius shells, polar rings, azimuth sectors) are searched in groups of
rings: a dense query on small patches and a pruned one that skips the groups a patch cannot reach,
with a batching rule that keeps the pruning under jax.vmap. spatial_transformer.py turns the hits
into the spun, azimuth-canonical coordinates the network reads.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import padding
from spinnet_jax.descriptor.ball_query import WORD_BITS, first_hits_few_words, pack_hits
from spinnet_jax.descriptor.presets import Preset

# Voxels per step of the dense query's loop (bounds its temporaries; see voxel_query_dense).
_DENSE_VOXEL_BLOCK = 2048


@functools.lru_cache(maxsize=None)
def voxel_centres(preset: Preset) -> np.ndarray:
  """Centres of the J x K x L spherical voxel grid, (J*K*L, 3) float32, order (j, k, l), l fastest.

  Shell j has radius R (j + 1/2) / J, ring k polar angle pi (k + 1/2) / K from +Z, sector l
  azimuth 2 pi (l + 1/2) / L from +X towards +Y. Computed in float64 and rounded once, as the
  published code does, which reproduces its centres bit for bit.
  """
  j, k, l = preset.radial_shells, preset.elevation_rings, preset.azimuth_sectors
  rho = (np.arange(j, dtype=np.float64) + 0.5) / j * preset.support_radius
  beta = (np.arange(k, dtype=np.float64) + 0.5) * np.pi / k
  alpha = (np.arange(l, dtype=np.float64) + 0.5) * 2.0 * np.pi / l
  rho, beta, alpha = np.meshgrid(rho, beta, alpha, indexing="ij")
  centres = np.stack([rho * (np.sin(beta) * np.cos(alpha)), rho * (np.sin(beta) * np.sin(alpha)),
                      rho * np.cos(beta)], axis=-1)
  centres = centres.reshape(-1, 3).astype(np.float32)
  centres.flags.writeable = False
  return centres


@functools.lru_cache(maxsize=None)
def sector_spins(preset: Preset) -> np.ndarray:
  """(L, 2, 2) float32 rotations Rz(-2 pi l / L) restricted to (x, y), built in float64."""
  angle = (-2.0 * np.pi * np.arange(preset.azimuth_sectors, dtype=np.float64)
           / preset.azimuth_sectors)
  c, s = np.cos(angle), np.sin(angle)
  spins = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2).astype(np.float32)
  spins.flags.writeable = False
  return spins


def _candidate_buckets(num_points: int) -> tuple[int, ...]:
  """Candidate-list sizes the voxel query chooses from: n, n/2, n/4, ... down to 64 points."""
  n = num_points + (-num_points) % WORD_BITS
  sizes = {n}
  divisor = 2
  while n // divisor >= 2 * WORD_BITS:
    sizes.add((n // divisor) // WORD_BITS * WORD_BITS)
    divisor *= 2
  return tuple(sorted(sizes))


def _rings_per_group(preset: Preset) -> int:
  """Elevation rings queried together: the divisor of K giving groups nearest 640 voxels."""
  target = 640 / preset.azimuth_sectors
  divisors = [d for d in range(1, preset.elevation_rings + 1) if preset.elevation_rings % d == 0]
  return min(divisors, key=lambda d: (abs(d - target), d))


@functools.lru_cache(maxsize=None)
def _query_groups(preset: Preset) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """The voxel query's work items: blocks of rings of one shell, with their candidate windows.

  Returns centres (G, rings * L, 3), and per group the shell radius and the polar-angle window
  [low, high] that holds every point of its voxel balls. A ball of radius R_v centred at
  distance r from the keypoint subtends at most asin(R_v / r) (everything when R_v >= r), and a
  point's polar angle differs from its ball centre's by at most the angle between them.
  """
  shells, rings, sectors = preset.radial_shells, preset.elevation_rings, preset.azimuth_sectors
  group = _rings_per_group(preset)
  radii = (np.arange(shells) + 0.5) / shells * preset.support_radius
  polar = (np.arange(rings) + 0.5) * np.pi / rings
  margin = 1e-3  # radians: far above float32 rounding of the points' polar angles
  low, high, radius = [], [], []
  for r in radii:
    half = np.pi if preset.voxel_radius >= r else np.arcsin(preset.voxel_radius / r)
    for first in range(0, rings, group):
      low.append(polar[first] - half - margin)
      high.append(polar[first + group - 1] + half + margin)
      radius.append(r)
  centres = voxel_centres(preset).reshape(shells * rings // group, group * sectors, 3)
  as32 = lambda x: np.asarray(x, np.float32)
  return centres, as32(radius), as32(low), as32(high)


def voxel_query(aligned: jax.Array, preset: Preset, index_dtype=jnp.int32
                ) -> tuple[jax.Array, jax.Array]:
  """Ball query of every voxel centre over one aligned patch, in the backend's best formulation.

  On CPU the pruned per-block query (`voxel_query_pruned`); elsewhere (GPU, TPU) the dense one
  (`voxel_query_dense`), whose regular work suits wide parallel hardware. Both give the same
  indices and counts (exact ball membership, first k_v hits in row order). The choice is made when
  the program is lowered for its device (`lax.platform_dependent`), not from the default backend.

  Args:
    aligned: (n, 3) aligned patch.
    preset: the grid geometry.
    index_dtype: integer type of the returned indices; int16 (n < 32768) halves the memory the
      voxel gathers read.

  Returns:
    indices: (V, k_v) first hits in row order (0 in unused slots), `index_dtype`.
    counts: (V,) int32 number of points strictly inside each voxel ball (not capped).
    Neither carries a gradient (`aligned` is read under `jax.lax.stop_gradient`).
  """
  # Integer-valued: the indices and counts have no derivative, so the search sees the points
  # through stop_gradient. Besides saying so, this keeps autodiff out of the pruned query, whose
  # custom_vmap switch has no JVP rule; gradients reach the points through the gathers of
  # `spun_coordinates`, which read the differentiable `aligned`.
  aligned = jax.lax.stop_gradient(aligned)
  return jax.lax.platform_dependent(
      aligned, cpu=functools.partial(voxel_query_pruned, preset=preset, index_dtype=index_dtype),
      default=functools.partial(voxel_query_dense, preset=preset, index_dtype=index_dtype))


def voxel_query_dense(aligned: jax.Array, preset: Preset, index_dtype=jnp.int32
                      ) -> tuple[jax.Array, jax.Array]:
  """`voxel_query` as a brute-force scan: every voxel ball tests every point of the patch.

  The voxels go through in blocks of `_DENSE_VOXEL_BLOCK` (a loop), because the slot search of a
  block holds a (words, k_v, voxels) comparison: for every voxel at once that is an order of
  magnitude more temporary memory per patch (docs/scaling.md has the figures). Each voxel is
  independent, so the indices and counts are the same.
  """
  n = aligned.shape[0]
  padded = padding.pad_rows(aligned, n + (-n) % WORD_BITS)
  valid = padding.word_mask(padded.shape[0], n)
  centres = voxel_centres(preset)
  num_voxels = centres.shape[0]
  blocks = -(-num_voxels // _DENSE_VOXEL_BLOCK)
  # The last block is filled up with copies of the first centre; their rows are dropped below.
  centres = padding.pad_rows(centres, blocks * _DENSE_VOXEL_BLOCK)

  def block(block_centres):
    words = pack_hits(block_centres, padded, preset.voxel_radius) & valid[None, :]
    return first_hits_few_words(words, preset.points_per_voxel)

  indices, counts = jax.lax.map(
      block, jnp.asarray(centres.reshape(blocks, _DENSE_VOXEL_BLOCK, 3)))
  indices = indices.reshape(-1, preset.points_per_voxel)[:num_voxels]
  counts = counts.reshape(-1)[:num_voxels]
  slot = jnp.arange(preset.points_per_voxel)[None, :]
  return jnp.where(slot < counts[:, None], indices, 0).astype(index_dtype), counts


def voxel_query_pruned(aligned: jax.Array, preset: Preset, index_dtype=jnp.int32
                       ) -> tuple[jax.Array, jax.Array]:
  """`voxel_query` that tests, per block of rings of one shell, only the points that can hit it.

  Exact (the same hits as a brute-force scan of all points), but each block only tests the points
  whose distance from the keypoint is within R_v of the shell radius and whose polar angle is
  inside the block's window (`_query_groups`). On a surface patch that is a few percent of the
  pairs of a full scan. The candidates keep their row order, so the first-k_v selection is
  unchanged. Each block picks the smallest candidate-list size that fits (one compiled body per
  size, shared by the blocks); under `jax.vmap` the whole batch takes the size its largest member
  needs (`_switch_keeping_pruning`), so batching keeps the work proportional to the candidates.
  """
  n = aligned.shape[0]
  centres, radius, low, high = (jnp.asarray(a) for a in _query_groups(preset))
  distance = jnp.sqrt(jnp.sum(aligned * aligned, axis=1))
  polar = jnp.arctan2(jnp.sqrt(aligned[:, 0] * aligned[:, 0] + aligned[:, 1] * aligned[:, 1]),
                      aligned[:, 2])
  # Candidate lists are filled up with the index of one extra row outside every voxel ball: a
  # gather's fill, not a padded cloud (`padding`), and safe here because a patch lies within the
  # support radius of its origin, so no point or voxel centre comes near 1e30. Masking the fill by
  # the candidate count instead would add an AND to every word of the hottest loop.
  padded = jnp.concatenate([aligned, jnp.full((1, 3), np.float32(1e30), aligned.dtype)])
  # Float32 rounding of distances is ~1e-7 R; the margin keeps the band test conservative.
  band = np.float32(preset.voxel_radius + 1e-4 * preset.support_radius)
  buckets = _candidate_buckets(n)

  def scan(size):
    # Everything arrives as an argument (nothing closed over), as custom_vmap requires.
    def run(candidate, block_centres, points):
      (rows,) = jnp.nonzero(candidate, size=size, fill_value=n)  # ascending: order is kept
      words = pack_hits(block_centres, points[rows], preset.voxel_radius)
      hits, hit_counts = first_hits_few_words(words, preset.points_per_voxel, slot_major=True)
      # The hits (k_v, voxels) index the candidate list; they are mapped back to patch rows and
      # transposed after the loop (`rows[hits]` here, inside the loop body, cost 5x more per
      # element on XLA:CPU).
      return hits, hit_counts, jnp.pad(rows, (0, buckets[-1] - size), constant_values=n)
    return run

  def block(args):
    block_centres, shell_radius, polar_low, polar_high = args
    candidate = ((jnp.abs(distance - shell_radius) < band) & (polar >= polar_low) &
                 (polar <= polar_high))
    count = jnp.sum(candidate)
    bucket = sum((count > size).astype(jnp.int32) for size in buckets[:-1])
    return _switch_keeping_pruning(bucket, tuple(scan(size) for size in buckets), candidate,
                                   block_centres, padded)

  hits, counts, rows = jax.lax.map(block, (centres, radius, low, high))
  indices = jnp.take_along_axis(rows.astype(index_dtype)[:, None, :],
                                hits.reshape(hits.shape[0], -1)[:, None, :], axis=2,
                                mode="promise_in_bounds").reshape(hits.shape)
  indices = jnp.swapaxes(indices, 1, 2)  # (blocks, voxels, k_v)
  slot = jnp.arange(preset.points_per_voxel)
  indices = jnp.where(slot < counts[..., None], indices, jnp.zeros((), index_dtype))
  return indices.reshape(-1, preset.points_per_voxel), counts.reshape(-1)


def _switch_keeping_pruning(index: jax.Array, branches: tuple, *operands: jax.Array):
  """`lax.switch(index, branches, *operands)` for branches that agree wherever a smaller one fits.

  Branch i handles candidate lists of up to size_i points, and every larger branch gives the same
  result, so under `jax.vmap` one branch, the largest any batch member needs, serves the whole
  batch. Plain `lax.switch` with a batched index becomes a select that runs every branch (all
  candidate sizes, ~2n points per block instead of the few percent a surface needs). Nested vmaps
  recurse through the rule.
  """

  @jax.custom_batching.custom_vmap
  def switch(index, *operands):
    return jax.lax.switch(index, branches, *operands)

  @switch.def_vmap
  def rule(axis_size, in_batched, index, *operands):
    del axis_size
    index_batched, *operands_batched = in_batched
    if index_batched:
      index = jnp.max(index)
    axes = tuple(0 if b else None for b in operands_batched)
    batched = tuple(jax.vmap(branch, in_axes=axes) for branch in branches)
    out = _switch_keeping_pruning(index, batched, *operands)
    return out, jax.tree_util.tree_map(lambda _: True, out)

  return switch(index, *operands)
