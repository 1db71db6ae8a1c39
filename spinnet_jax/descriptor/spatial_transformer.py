"""The spatial point transformer: a patch of points becomes a rotation-robust cylindrical volume.

SpinNet (section 3.1 of the paper, docs/model.md section 2) centres a patch on its keypoint, aligns it
to a reference axis (the normal-like eigenvector of the patch's scatter matrix, oriented towards
the sensor), queries a spherical grid of J x K x L voxel balls for their first k_v points, and
spins every voxel's points to a canonical azimuth. The result is equivariant to rotations of the
aligned patch about +Z by multiples of 2 pi / L: such a rotation rolls the volume along the
azimuth axis and changes nothing else.

Everything here is a pure function of static-shaped arrays, so it can be `jit`ted and `vmap`ped.
The per-patch functions take one patch; the public `cylindrical_volume*` functions take a batch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor.ball_query import WORD_BITS, first_hits_few_words, pack_hits
from spinnet_jax.descriptor.presets import Preset

# Voxels per step of the dense query's loop (bounds its temporaries; see voxel_query_dense).
_DENSE_VOXEL_BLOCK = 2048
# Full float32 for the few small products here: JAX's default on GPU is TF32, which would move
# points across voxel boundaries. On CPU it changes nothing.
_FULL = jax.lax.Precision.HIGHEST


def reference_axis(offsets: jax.Array, keypoint: jax.Array) -> jax.Array:
  """The local reference axis of one patch, oriented towards the sensor at the origin.

  Args:
    offsets: (n, 3) float32, patch points minus the keypoint (all rows, duplicates included).
    keypoint: (3,) the keypoint in the sensor frame; only its direction from the origin is used.

  Returns:
    (3,) unit eigenvector of sum_i d_i d_i^T for its smallest eigenvalue, with
    dot(axis, keypoint) <= 0 (pointing from the surface towards the sensor).
  """
  # Not mean-centred and not divided by n: the published model's scatter matrix. The published
  # float32 matrix product is nearly exact; a naive float32 sum over 2048 rows is not (relative
  # error ~3e-6, enough to move the axis by 1e-6 and points across voxel boundaries), so the
  # products are summed pairwise (error ~1 ulp).
  scatter = _pairwise_sum(offsets[:, :, None] * offsets[:, None, :])
  _, eigenvectors = jnp.linalg.eigh(scatter, symmetrize_input=False)
  axis = eigenvectors[:, 0]
  axis = jnp.where(jnp.dot(axis, keypoint, precision=_FULL) > 0, -axis, axis)
  return axis / jnp.linalg.norm(axis)


def _pairwise_sum(x: jax.Array) -> jax.Array:
  """Sums `x` over its first axis as a balanced binary tree (static shapes, any length)."""
  while x.shape[0] > 1:
    if x.shape[0] % 2:
      x = jnp.concatenate([x, jnp.zeros_like(x[:1])])
    x = x[0::2] + x[1::2]
  return x[0]


def alignment_rotation(axis: jax.Array) -> jax.Array:
  """The minimal rotation R taking the unit `axis` onto +Z (Rodrigues' formula), R @ axis = e_z.

  Follows the published float32 arithmetic (axis z x e_z normalised with a 1e-12 floor, angle
  arccos(z_z)) so the released weights see the same aligned points. Two degenerate cases of the
  published code are fixed rather than kept: the cosine is clipped to [-1, 1] (the published code
  returns NaN when rounding pushes it past 1), and an axis equal to -e_z gets a half turn about X
  (the published code returns the identity there, which leaves the patch upside down).
  """
  e_z = jnp.array([0.0, 0.0, 1.0], axis.dtype)
  cross = jnp.cross(axis, e_z)
  cross_norm = jnp.linalg.norm(cross)
  c = cross / jnp.maximum(cross_norm, 1e-12)
  cos_theta = jnp.clip(axis[2] / jnp.maximum(jnp.linalg.norm(axis), 1e-8), -1.0, 1.0)
  theta = jnp.arccos(cos_theta)
  k = jnp.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]], axis.dtype)
  rotation = (jnp.eye(3, dtype=axis.dtype) + jnp.sin(theta) * k +
              (1.0 - jnp.cos(theta)) * jnp.matmul(k, k, precision=_FULL))
  half_turn_x = jnp.diag(jnp.array([1.0, -1.0, -1.0], axis.dtype))
  degenerate = cross_norm < 1e-12
  return jnp.where(degenerate, jnp.where(axis[2] < 0, half_turn_x, jnp.eye(3, dtype=axis.dtype)),
                   rotation)


def aligned_patch(offsets: jax.Array, keypoint: jax.Array, use_reference_axis: bool) -> jax.Array:
  """Rotates one centred patch (n, 3) so its reference axis is +Z (or returns it unchanged)."""
  if not use_reference_axis:
    return offsets
  rotation = alignment_rotation(reference_axis(offsets, keypoint))
  # a_k = R d_k, computed as D @ R^T like the published model.
  return jnp.matmul(offsets, rotation.T, precision=_FULL)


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
def _sector_spins(preset: Preset) -> np.ndarray:
  """(L, 2, 2) float32 rotations Rz(-2 pi l / L) restricted to (x, y), built in float64."""
  angle = -2.0 * np.pi * np.arange(preset.azimuth_sectors, dtype=np.float64) / preset.azimuth_sectors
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
  padded = jnp.concatenate([aligned, jnp.full(((-n) % WORD_BITS, 3), np.float32(1e30),
                                              aligned.dtype)])
  centres = voxel_centres(preset)
  num_voxels = centres.shape[0]
  blocks = -(-num_voxels // _DENSE_VOXEL_BLOCK)
  # Padding centres far away hit nothing; their rows are dropped below.
  centres = np.concatenate([centres, np.full((blocks * _DENSE_VOXEL_BLOCK - num_voxels, 3),
                                             1e30, np.float32)])

  def block(block_centres):
    words = pack_hits(block_centres, padded, preset.voxel_radius)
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
  # The row past the end is a point far outside every ball: candidate lists are padded with it.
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


def spun_coordinates(aligned: jax.Array, indices: jax.Array, counts: jax.Array,
                     preset: Preset) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Local, azimuth-canonical coordinates of every voxel's points as three (..., V, k_v) arrays.

  Works on one patch or a batch (leading axes of `aligned` (..., n, 3), `indices` (..., V, k_v)
  and `counts` (..., V)). Planar x, y, z arrays vectorise better than a trailing axis of 3 and
  let the network's point layer consume them without a stored volume (`SpinNet.from_coordinates`).
  """
  if aligned.ndim not in (2, 3):
    raise ValueError(f"aligned points must be (n, 3) or (B, n, 3), got {aligned.shape}.")
  centres = voxel_centres(preset)
  slot = jnp.arange(preset.points_per_voxel)
  filled = slot < counts[..., None]
  if preset.empty_voxel == "published":
    # Quirk kept for weight parity: the published kernel leaves index 0 in every slot of an empty
    # voxel and masks all but slot 0, so an empty voxel carries the offset of patch row 0.
    filled = filled | ((counts[..., None] == 0) & (slot == 0))
  local = [jnp.where(filled, _take_rows(aligned[..., axis], indices) - centres[:, axis, None], 0.0)
           for axis in range(3)]
  # Sector l is turned by -2 pi l / L about +Z: (x, y) -> (c x - s y, s x + c y).
  spins = _sector_spins(preset)
  voxels_per_sector = centres.shape[0] // preset.azimuth_sectors
  cos = jnp.asarray(np.tile(spins[:, 0, 0], voxels_per_sector))[:, None]
  sin = jnp.asarray(np.tile(spins[:, 1, 0], voxels_per_sector))[:, None]
  x, y, z = local
  return cos * x - sin * y, sin * x + cos * y, z


def _take_rows(values: jax.Array, rows: jax.Array) -> jax.Array:
  """values[..., rows] per batch member: (n,) or (B, n) values, (..., V, k) or (B, V, k) rows.

  One flat gather with XLA's own bounds handling (`promise_in_bounds`: XLA clamps) instead of
  a vmapped gather with jnp's default masking: the rows come from `voxel_query` and are always in
  range, and on XLA:CPU the flat form is the faster one (docs/speed.md).
  """
  if values.ndim == 1:
    return values.at[rows].get(mode="promise_in_bounds")
  batch, n = values.shape
  offsets = (jnp.arange(batch, dtype=jnp.int32) * n).reshape((batch,) + (1,) * (rows.ndim - 1))
  return values.reshape(-1).at[rows.astype(jnp.int32) + offsets].get(mode="promise_in_bounds")


def spun_voxels(aligned: jax.Array, preset: Preset) -> jax.Array:
  """Local, azimuth-canonical coordinates of every voxel's points: (V, k_v, 3)."""
  indices, counts = voxel_query(aligned, preset)
  return jnp.stack(spun_coordinates(aligned, indices, counts, preset), axis=-1)


def patch_volume(offsets: jax.Array, keypoint: jax.Array, preset: Preset) -> jax.Array:
  """Cylindrical volume of one centred patch: (J, K, L, k_v, 3) float32.

  Args:
    offsets: (n, 3) patch points minus the keypoint (the keypoint's own row is 0).
    keypoint: (3,) the keypoint in the sensor frame (orients the reference axis).
    preset: the grid geometry.
  """
  aligned = aligned_patch(offsets, keypoint, preset.use_reference_axis)
  return spun_voxels(aligned, preset).reshape(preset.volume_shape)


def voxel_lookup(offsets: jax.Array, keypoints: jax.Array, preset: Preset
                 ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Aligned points and voxel query results of a batch of centred patches.

  Args:
    offsets: (B, n, 3) float32, points minus their keypoint.
    keypoints: (B, 3) keypoints in the sensor frame.
    preset: the grid geometry (static).

  Returns:
    aligned (B, n, 3), indices (B, V, k_v) and counts (B, V), as `voxel_query` gives them
    (indices int16 when n < 32768, else int32).
  """
  offsets = jnp.asarray(offsets, jnp.float32)
  keypoints = jnp.asarray(keypoints, jnp.float32)

  # Row indices in int16 where they fit: the per-patch loop writes them and three gathers read
  # them, so half the bytes is less memory traffic.
  index_dtype = jnp.int16 if offsets.shape[1] <= np.iinfo(np.int16).max else jnp.int32

  def one(args):
    aligned = aligned_patch(*args, preset.use_reference_axis)
    return (aligned,) + voxel_query(aligned, preset, index_dtype)

  # On CPU a loop rather than vmap over the batch keeps one patch's bit masks alive at a time and
  # stops XLA from duplicating the ordered selection into its consumers (docs/speed.md); the
  # gathers that follow are batched outside the loop, where XLA:CPU runs them faster. Wide
  # parallel devices want the whole batch at once.
  return jax.lax.platform_dependent(
      offsets, keypoints, cpu=lambda o, k: jax.lax.map(one, (o, k)),
      default=lambda o, k: jax.vmap(lambda *a: one(a))(o, k))


def voxel_coordinates(offsets: jax.Array, keypoints: jax.Array, preset: Preset
                      ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """A batch's cylindrical volumes as planar x, y, z arrays, each (B, J, K, L, k_v)."""
  aligned, indices, counts = voxel_lookup(offsets, keypoints, preset)
  shape = (aligned.shape[0],) + preset.volume_shape[:-1]
  return tuple(c.reshape(shape) for c in spun_coordinates(aligned, indices, counts, preset))


def cylindrical_volume_from_offsets(offsets: jax.Array, keypoints: jax.Array,
                                    preset: Preset) -> jax.Array:
  """Cylindrical volumes of a batch of centred patches.

  Args:
    offsets: (B, n, 3) float32, points minus their keypoint.
    keypoints: (B, 3) keypoints in the sensor frame.
    preset: the grid geometry (static).

  Returns:
    (B, J, K, L, k_v, 3) float32.
  """
  return jnp.stack(voxel_coordinates(offsets, keypoints, preset), axis=-1)


def cylindrical_volume(patches: jax.Array, preset: Preset) -> jax.Array:
  """Cylindrical volumes of a batch of patches whose LAST row is the keypoint.

  Args:
    patches: (B, n, 3) float32 points in the sensor frame; row n-1 is the keypoint.
    preset: the grid geometry (static).

  Returns:
    (B, J, K, L, k_v, 3) float32.
  """
  patches = jnp.asarray(patches, jnp.float32)
  keypoints = patches[:, -1, :]
  return cylindrical_volume_from_offsets(patches - keypoints[:, None, :], keypoints, preset)
