"""The spatial point transformer: a patch of points becomes a rotation-robust cylindrical volume.

SpinNet (section 3.1 of the paper, docs/model.md section 2) centres a patch on its keypoint, aligns
it to a reference axis (the normal-like eigenvector of the patch's scatter matrix, oriented towards
the sensor), queries a spherical grid of J x K x L voxel balls for their first k_v points, and
spins every voxel's points to a canonical azimuth. The result is equivariant to rotations of the
aligned patch about +Z by multiples of 2 pi / L: such a rotation rolls the volume along the
azimuth axis and changes nothing else.

The voxel search itself is `spinnet_jax.descriptor.voxel_query`. Everything here is a pure function
of static-shaped arrays, so it can be `jit`ted and `vmap`ped. The per-patch functions take one
patch; the public `cylindrical_volume*` functions take a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor.presets import Preset
from spinnet_jax.descriptor.voxel_query import sector_spins, voxel_centres, voxel_query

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
  spins = sector_spins(preset)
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
