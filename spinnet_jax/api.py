"""The public descriptor API: clouds or patches in, SpinNet descriptors out.

`describe` is the user-facing path. Given concrete arrays it validates them, centres patches in
float64, runs in memory-bounded chunks with a progress bar and splits each chunk across the local
devices; given tracers (inside the user's `jax.jit` or `jax.vmap`) it runs the pure float32 path.
`describe_patches` takes ready patches; `make_describe_fn` returns a pure function, with a form
that takes the weights as an argument, for the user's own JAX code. Every entry takes the
network's `precision`: "float32" (the default, parity with the published model) or "bfloat16"
(opt-in, for GPUs), each with its own compiled program.
"""

from __future__ import annotations

import logging
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import batching
from spinnet_jax.descriptor import compilation
from spinnet_jax.descriptor import input_checks
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import patches as patches_lib
from spinnet_jax.descriptor import programs
from spinnet_jax.descriptor import spatial_transformer
from spinnet_jax.errors import InputError
from spinnet_jax.descriptor.presets import Preset, get_preset
from spinnet_jax.progress import progress_bar
# The batching rules are part of the API's contract (tests and benchmarks read them here too).
from spinnet_jax.descriptor.batching import (  # noqa: F401
    DEFAULT_CPU_BATCH, cloud_rows, network_batch, neighbour_search)

logger = logging.getLogger(__name__)

ModelLike = Any  # a preset name, a checkpoint path, or a `SpinNetModel`


def _is_jax(x) -> bool:
  return isinstance(x, jax.Array)


def _is_traced(*xs) -> bool:
  return any(isinstance(leaf, jax.core.Tracer) for x in xs for leaf in jax.tree.leaves(x))


def _finish(raw: np.ndarray, normalize: bool, where: str) -> np.ndarray:
  bad = ~np.isfinite(raw).all(axis=1)
  if bad.any():
    raise FloatingPointError(f"Non-finite descriptors for {where} "
                             f"{np.flatnonzero(bad)[:5].tolist()}"
                             "; please report this with the input that caused it.")
  return np.asarray(model_lib.normalize(raw)) if normalize else raw


def describe(points: np.ndarray | jax.Array, keypoints: np.ndarray | jax.Array, *,
             model: ModelLike = "3dmatch", seed: int = 0, key: jax.Array | None = None,
             batch_size: int | None = None, normalize: bool = True,
             sensor: np.ndarray | jax.Array | tuple[float, float, float] = (0.0, 0.0, 0.0),
             precision: compilation.Precision = "float32") -> np.ndarray | jax.Array:
  """SpinNet descriptors of keypoints on a point cloud.

  Builds one patch per keypoint (docs/model.md section 1, reproducible from `seed` or `key`), maps
  it to a cylindrical volume and runs the network, in memory-bounded chunks split across
  `jax.local_devices()`. Inside `jax.jit` or `jax.vmap` (traced arguments) it runs the pure path
  instead: float32 coordinates throughout, no value checks, progress bar or warnings.

  Args:
    points: (N, 3) cloud in the sensor frame (the reference axis is oriented towards the sensor),
      in the preset's units (metres for the published presets). float64 keeps its precision on
      concrete input: patches are centred on their keypoint in float64 before the cast to
      float32, so large offsets (UTM coordinates) are fine.
    keypoints: (K, 3) keypoints in the same frame (usually points of the cloud). K = 0 (or
      `[]`) gives a (0, 32) result.
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    seed: seed of the random patch sampling, used when `key` is None.
    key: a PRNG key (`jax.random.key`) for the patch sampling, instead of `seed`.
    batch_size: patches per network call (default 8 on CPU; on accelerators as many as
      the device's free memory holds, `spinnet_jax.descriptor.device_memory`); calls with
      fewer patches run at the next power of two.
    normalize: return L2-normalised descriptors (what matching uses) rather than the raw output.
    sensor: (3,) sensor position in the cloud's frame. The reference axis of each patch is
      oriented towards it; the published model assumes the sensor at the origin (the default).
      Moving the cloud, keypoints and sensor together leaves the descriptors unchanged.
    precision: the network's arithmetic. "float32" (default) is the parity mode: full float32
      convolutions on every backend. "bfloat16" is opt-in: each convolution's inputs and weights
      are rounded to bfloat16 and accumulated in float32, meant for GPUs' tensor cores (not
      faster on CPU, where XLA computes bfloat16 convolutions in float32), with descriptors
      within cosine ~0.9999 of float32 (docs/speed.md). The neighbour search and
      the spatial transformer stay float32 either way. Each precision has its own compiled
      program.

  Returns:
    (K, 32) float32 descriptors: numpy for numpy input, a jax.Array for jax input.
  """
  network_lib.check_precision(precision)
  input_checks.check_shape(points, "points")
  input_checks.check_shape(keypoints, "keypoints", rows="K")
  if key is not None:
    input_checks.check_key(key)
  if batch_size is not None:
    input_checks.check_batch_size(batch_size)
  loaded = model_lib.load_pretrained(model)
  batch_size = batch_size or batching.default_batch_size(loaded, precision)
  if _is_traced(points, keypoints, key, sensor):
    return pure_describe(loaded.graphdef, loaded.params, loaded.preset, points, keypoints,
                         jax.random.key(seed) if key is None else key, sensor=sensor,
                         batch_size=batch_size, normalize=normalize, precision=precision)
  return_jax = _is_jax(points) or _is_jax(keypoints)
  input_checks.warn_low_precision(points, keypoints)
  cloud = input_checks.as_points(points, "points")
  queries = input_checks.as_points(keypoints, "keypoints", allow_empty=True)
  preset = loaded.preset
  if queries.shape[0] == 0:
    empty = np.zeros((0, 32), np.float32)
    return jnp.asarray(empty) if return_jax else empty

  cloud64 = cloud.astype(np.float64)
  queries64 = queries.astype(np.float64)
  sensor64 = np.asarray(sensor, np.float64)
  if sensor64.shape != (3,) or not np.isfinite(sensor64).all():
    raise InputError(f"sensor must be a finite (3,) position, got {sensor!r}.")
  # The neighbour search runs in float32 around a local origin, so that large absolute coordinates
  # do not cost precision; the patches themselves are centred in float64 below.
  origin = np.round(cloud64.mean(axis=0)) if np.abs(cloud64).max() > 1e4 else np.zeros(3)
  cloud32 = (cloud64 - origin).astype(np.float32)
  order = batching.scan_order(cloud.shape[0], jax.random.key(seed) if key is None else key)
  indices, counts = batching.neighbours(cloud32, order, (queries64 - origin).astype(np.float32),
                                        preset)
  # Every keypoint's count is known before the network runs: the warnings cover all of them and
  # the error comes before any expensive work.
  input_checks.check_scale(cloud64, counts, preset)

  def offsets_of(start: int, stop: int) -> np.ndarray:
    rows = indices[start:stop]
    centred = cloud64[np.maximum(rows, 0)] - queries64[start:stop, None, :]
    return np.where((rows < 0)[..., None], 0.0, centred).astype(np.float32)

  progress = progress_bar(queries.shape[0], f"SpinNet ({preset.name})", "patch")
  try:
    # The network sees keypoints only through the axis orientation: relative to the sensor.
    raw = batching.run_network(loaded, offsets_of, (queries64 - sensor64).astype(np.float32),
                               batch_size, progress, precision)
  finally:
    progress.close()
  out = _finish(raw, normalize, "keypoints")
  return jnp.asarray(out) if return_jax else out


def describe_patches(patches: np.ndarray | jax.Array, *, model: ModelLike = "3dmatch",
                     normalize: bool = True, batch_size: int | None = None,
                     precision: compilation.Precision = "float32") -> np.ndarray | jax.Array:
  """SpinNet descriptors of ready patches whose LAST row is the keypoint.

  Args:
    patches: (B, n, 3) points in the sensor frame; n must equal the preset's points_per_patch
      for weight parity (other n work but change the statistics the network was trained on).
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    normalize: L2-normalise the descriptors.
    batch_size: patches per network call; each call is split across `jax.local_devices()`.
    precision: the network's arithmetic, "float32" (default, parity with the published model)
      or "bfloat16" (opt-in, for GPUs); see `describe`.

  Returns:
    (B, 32) float32 descriptors, numpy for numpy input, jax.Array for jax input.
  """
  network_lib.check_precision(precision)
  return_jax = _is_jax(patches)
  arr = np.asarray(patches)
  if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] < 2:
    raise InputError(f"patches must have shape (B, n, 3) with n >= 2 and the keypoint as the last "
                     f"row, got {arr.shape}.")
  if not np.isfinite(arr).all():
    raise InputError("patches contain NaN or Inf; remove those points first.")
  if batch_size is not None:
    input_checks.check_batch_size(batch_size)
  input_checks.warn_low_precision(arr)
  loaded = model_lib.load_pretrained(model)
  if arr.shape[0] == 0:
    empty = np.zeros((0, 32), np.float32)
    return jnp.asarray(empty) if return_jax else empty
  arr = arr.astype(np.float32)
  keypoints = arr[:, -1, :]
  offsets = arr - keypoints[:, None, :]  # float32 subtraction, as the published model centres
  progress = progress_bar(arr.shape[0], f"SpinNet ({loaded.preset.name})", "patch")
  try:
    raw = batching.run_network(loaded, lambda start, stop: offsets[start:stop], keypoints,
                       batch_size or batching.default_batch_size(loaded, precision), progress,
                       precision)
  finally:
    progress.close()
  out = _finish(raw, normalize, "patches")
  return jnp.asarray(out) if return_jax else out


def cylindrical_volume(patches, preset: str | Preset = "3dmatch") -> jax.Array:
  """Cylindrical volumes (B, J, K, L, k_v, 3) of patches (B, n, 3) whose last row is the keypoint.

  Pure and jittable with a static preset; see `spinnet_jax.descriptor.spatial_transformer`.
  """
  return spatial_transformer.cylindrical_volume(patches, get_preset(preset))


def pure_describe(graphdef, params, preset: Preset, points: jax.Array, keypoints: jax.Array,
                  key: jax.Array, *, sensor=None, num_valid=None,
                  batch_size: int = DEFAULT_CPU_BATCH, normalize: bool = True,
                  precision: compilation.Precision = "float32") -> jax.Array:
  """Descriptors (K, 32) of keypoints on a cloud, pure JAX (float32 coordinates throughout).

  The computation behind `make_describe_fn` and `describe` on traced input: the patches are
  built from `key`, and the network runs on `batch_size` patches at a time with `lax.map`, as the
  eager path's compiled program does, to bound memory. `precision` (static) is the network's
  arithmetic, as in `describe`. `num_valid` (may be traced): only the first `num_valid` rows of
  `points` are the cloud, the rest padding that no patch uses; the descriptors are those of
  `points[:num_valid]`.
  """
  network_lib.check_precision(precision)
  input_checks.check_shape(points, "points")
  input_checks.check_shape(keypoints, "keypoints", rows="K")
  input_checks.check_key(key)
  points = jnp.asarray(points, jnp.float32)
  keypoints = jnp.asarray(keypoints, jnp.float32)
  num = keypoints.shape[0]
  if num == 0:
    return jnp.zeros((0, 32), jnp.float32)
  offsets, _ = patches_lib.extract_patches(points, keypoints, preset, key=key,
                                           num_valid=num_valid)
  if sensor is not None:
    keypoints = keypoints - jnp.asarray(sensor, jnp.float32)
  batch = min(batch_size, num)
  pad = (-num) % batch
  if pad:
    offsets = jnp.concatenate([offsets, jnp.repeat(offsets[:1], pad, 0)])
    keypoints = jnp.concatenate([keypoints, jnp.repeat(keypoints[:1], pad, 0)])

  def one_batch(args):
    return programs.batch_coordinates_descriptors(graphdef, params, *args, preset, precision)

  raw = jax.lax.map(one_batch, (offsets.reshape(-1, batch, *offsets.shape[1:]),
                                keypoints.reshape(-1, batch, 3)))
  raw = raw.reshape(-1, raw.shape[-1])[:num]
  return model_lib.normalize(raw) if normalize else raw


class DescribeFn:
  """A pure `(points (N, 3), keypoints (K, 3), key) -> (K, 32)` descriptor function.

  Calling it uses the model's weights as constants of the user's program; `apply(params, ...)`
  takes them as an argument instead (pass `fn.params`, or other weights of the same network),
  so that a jitted caller gets them as a device buffer rather than baked into the executable.
  Both take keyword arguments, each may be traced (and batched under `jax.vmap`):

  - `sensor`: (3,) sensor position in the cloud's frame (default the origin), as in `describe`.
  - `num_valid`: the cloud is `points[:num_valid]`, the rows after it padding that no patch
    uses, so clouds of different sizes padded to one N share a program and `jax.vmap` needs no
    far-away padding trick; the descriptors equal those of the unpadded cloud with the same key.
  - `precision` ("float32" or "bfloat16", a static Python string) overrides the function's own.

  Attributes:
    params: the model's weights, values (an `nnx.State` of jax.Arrays, a new container on each
      access, as `SpinNetModel.params`).
    preset: the patch geometry.
    precision: the network's arithmetic when a call names none.
  """

  def __init__(self, model: model_lib.SpinNetModel, normalize: bool, batch_size: int,
               precision: compilation.Precision = "float32"):
    self._params = model.params
    self.preset = model.preset
    self.precision = network_lib.check_precision(precision)
    self._graphdef = model.graphdef
    self._normalize = normalize
    self._batch_size = batch_size

  def apply(self, params, points: jax.Array, keypoints: jax.Array, key: jax.Array, *,
            sensor=None, num_valid=None,
            precision: compilation.Precision | None = None) -> jax.Array:
    """Descriptors with `params` as the network's weights."""
    return pure_describe(self._graphdef, params, self.preset, points, keypoints, key,
                         sensor=sensor, num_valid=num_valid, batch_size=self._batch_size,
                         normalize=self._normalize,
                         precision=self.precision if precision is None else precision)

  def __call__(self, points: jax.Array, keypoints: jax.Array, key: jax.Array, *,
               sensor=None, num_valid=None,
               precision: compilation.Precision | None = None) -> jax.Array:
    return self.apply(self._params, points, keypoints, key, sensor=sensor, num_valid=num_valid,
                      precision=precision)

  @property
  def params(self):
    return jax.tree.map(lambda x: x, self._params)


def make_describe_fn(model: ModelLike = "3dmatch", *, normalize: bool = True,
                     batch_size: int | None = None,
                     precision: compilation.Precision = "float32") -> DescribeFn:
  """A pure function `(points (N, 3), keypoints (K, 3), key) -> (K, 32)` descriptors.

  Usable under `jax.jit`, `jax.vmap` and `jax.grad` (docs/functional.md says what the gradient
  means); `sensor=` and `num_valid=` (padded clouds) as `DescribeFn` describes. Coordinates are
  float32 throughout (centre large-offset clouds yourself first), the patch order is drawn from
  `key` for random-sampling presets, and patches are processed `batch_size` at a time with `lax.map`
  to bound memory. Its `apply(params, points, keypoints, key)` takes the weights as an argument.
  Under your own `jax.jit` the program compiles with your XLA options, not spinnet_jax's; the
  network is as fast with XLA's defaults on CPU (docs/speed.md).

  Args:
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    normalize: return L2-normalised descriptors.
    batch_size: patches per `lax.map` step (default 8 on CPU; on accelerators what the
      device's memory holds, `spinnet_jax.descriptor.device_memory`).
    precision: the network's arithmetic, "float32" (default, parity with the published model)
      or "bfloat16" (opt-in, for GPUs); see `describe`.

  Returns:
    A `DescribeFn`.
  """
  network_lib.check_precision(precision)
  if batch_size is not None:
    input_checks.check_batch_size(batch_size)
  loaded = model_lib.load_pretrained(model)
  return DescribeFn(loaded, normalize, batch_size or batching.default_batch_size(loaded, precision),
                    precision)

