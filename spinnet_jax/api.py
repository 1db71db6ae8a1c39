"""The public descriptor API: clouds or patches in, SpinNet descriptors out.

`describe` is the user-facing path (validation, float64-precise centring, memory-bounded chunks,
a progress bar on a terminal); `describe_patches` takes ready patches; `make_describe_fn` returns
a pure function for use under `jax.jit`/`jax.vmap` in the user's own JAX code.
"""

from __future__ import annotations

import logging
import sys
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax import model as model_lib
from spinnet_jax import patches as patches_lib
from spinnet_jax import spatial_transformer
from spinnet_jax.presets import Preset, get_preset

logger = logging.getLogger(__name__)

# Peak memory per patch of the jitted pipeline is ~30 MB (3dmatch grid); this default keeps a
# chunk within a few hundred MB on CPU. GPUs amortise better over larger chunks.
DEFAULT_CPU_BATCH = 8
DEFAULT_ACCELERATOR_BATCH = 64
# Keypoints whose neighbour search runs at once (bit masks of N/8 bytes each).
_SEARCH_CHUNK = 256


def _default_batch_size() -> int:
  return DEFAULT_CPU_BATCH if jax.default_backend() == "cpu" else DEFAULT_ACCELERATOR_BATCH


def _is_jax(x) -> bool:
  return isinstance(x, jax.Array)


def _as_points(x, what: str, *, allow_empty: bool = False) -> np.ndarray:
  try:
    arr = np.asarray(x)
  except Exception as e:  # pylint: disable=broad-except
    raise TypeError(f"{what} must be an array of shape (N, 3), got {type(x).__name__}.") from e
  if arr.ndim != 2 or arr.shape[1] != 3:
    raise ValueError(f"{what} must have shape (N, 3), got {arr.shape}. Pass xyz columns only "
                     "(drop colours, normals or intensity).")
  if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
    raise TypeError(f"{what} must be numeric, got dtype {arr.dtype}.")
  if arr.shape[0] == 0 and not allow_empty:
    raise ValueError(f"{what} is empty (shape {arr.shape}); give at least one point.")
  bad = ~np.isfinite(arr).all(axis=1)
  if bad.any():
    rows = np.flatnonzero(bad)
    raise ValueError(f"{what} has {rows.size} rows with NaN or Inf (first rows: "
                     f"{rows[:5].tolist()}); remove them before describing.")
  return arr


def _check_scale(points: np.ndarray, counts: np.ndarray, preset: Preset) -> None:
  """Stops clouds whose units do not fit the preset (millimetres for a metre preset)."""
  extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
  hint = ""
  if extent > 1000 * preset.support_radius:
    hint = (f" The cloud spans {extent:.4g} units; with radius {preset.support_radius} this looks "
            "like millimetres: divide the coordinates by 1000.")
  elif extent < 2 * preset.support_radius:
    hint = (f" The cloud spans only {extent:.4g} units, smaller than the patch diameter "
            f"{2 * preset.support_radius}; rescale it or use a preset with a smaller radius.")
  lonely = counts <= 1
  if lonely.all():
    raise ValueError(
        f"No keypoint has a neighbour within the support radius {preset.support_radius} of preset "
        f"{preset.name!r}.{hint or ' Check the units of the cloud and that the keypoints lie on it.'}")
  median = float(np.median(counts))
  if hint and median < 0.05 * preset.points_per_patch:
    logger.warning("Median neighbour count %.0f is low for preset %r.%s", median, preset.name,
                   hint)
  if lonely.any():
    logger.warning("%d of %d keypoints have no neighbour within %.3g (rows %s...); their patches "
                   "hold only the keypoint and their descriptors carry no information.",
                   int(lonely.sum()), counts.size, preset.support_radius,
                   np.flatnonzero(lonely)[:5].tolist())


def _progress(total: int, desc: str):
  """A progress bar on interactive terminals, a no-op object elsewhere."""
  if sys.stderr.isatty() and total > 1:
    try:
      from tqdm.auto import tqdm  # pylint: disable=g-import-not-at-top
      return tqdm(total=total, desc=desc, unit="patch")
    except ImportError:
      pass

  class _Silent:
    def update(self, _):
      pass

    def close(self):
      pass

  return _Silent()


def _run_chunks(model: model_lib.SpinNetModel, offsets: np.ndarray, keypoints: np.ndarray,
                batch_size: int, progress) -> np.ndarray:
  """Raw descriptors of centred patches in fixed-size chunks (one compilation)."""
  total = offsets.shape[0]
  out = np.empty((total, 32), np.float32)
  for start in range(0, total, batch_size):
    stop = min(start + batch_size, total)
    chunk_offsets, chunk_keypoints = offsets[start:stop], keypoints[start:stop]
    if stop - start < batch_size:  # pad the last chunk so its shape, and the program, stay fixed
      pad = batch_size - (stop - start)
      chunk_offsets = np.concatenate([chunk_offsets, np.repeat(chunk_offsets[:1], pad, 0)])
      chunk_keypoints = np.concatenate([chunk_keypoints, np.repeat(chunk_keypoints[:1], pad, 0)])
    out[start:stop] = np.asarray(model.describe_offsets(chunk_offsets, chunk_keypoints))[
        :stop - start]
    progress.update(stop - start)
  return out


def _finish(raw: np.ndarray, normalize: bool, where: str) -> np.ndarray:
  bad = ~np.isfinite(raw).all(axis=1)
  if bad.any():
    raise FloatingPointError(f"Non-finite descriptors for {where} {np.flatnonzero(bad)[:5].tolist()}"
                             "; please report this with the input that caused it.")
  return np.asarray(model_lib.normalize(raw)) if normalize else raw


def describe(points, keypoints, *, model="3dmatch", seed: int = 0, batch_size: int | None = None,
             normalize: bool = True, sensor=(0.0, 0.0, 0.0)):
  """SpinNet descriptors of keypoints on a point cloud.

  Builds one patch per keypoint (SPEC.md section 1, reproducible from `seed`), maps it to a
  cylindrical volume and runs the network, in memory-bounded chunks.

  Args:
    points: (N, 3) cloud in the sensor frame (the reference axis is oriented towards the origin),
      in the preset's units (metres for the published presets). float64 keeps its precision:
      patches are centred on their keypoint in float64 before the cast to float32, so large
      offsets (UTM coordinates) are fine.
    keypoints: (K, 3) keypoints in the same frame (usually points of the cloud). K = 0 gives a
      (0, 32) result.
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    seed: seed of the random patch sampling ("random" presets).
    batch_size: patches per network call (default 8 on CPU, 64 on accelerators).
    normalize: return L2-normalised descriptors (what matching uses) rather than the raw output.
    sensor: (3,) sensor position in the cloud's frame. The reference axis of each patch is
      oriented towards it; the published model assumes the sensor at the origin (the default).
      Moving the cloud, keypoints and sensor together leaves the descriptors unchanged.

  Returns:
    (K, 32) float32 descriptors, numpy for numpy input and a jax.Array for jax input.
  """
  return_jax = _is_jax(points) or _is_jax(keypoints)
  cloud = _as_points(points, "points")
  queries = _as_points(keypoints, "keypoints", allow_empty=True)
  loaded = model_lib.load_pretrained(model)
  preset = loaded.preset
  batch_size = batch_size or _default_batch_size()
  if batch_size < 1:
    raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
  if queries.shape[0] == 0:
    empty = np.zeros((0, 32), np.float32)
    return jnp.asarray(empty) if return_jax else empty

  cloud64 = cloud.astype(np.float64)
  queries64 = queries.astype(np.float64)
  sensor64 = np.asarray(sensor, np.float64)
  if sensor64.shape != (3,) or not np.isfinite(sensor64).all():
    raise ValueError(f"sensor must be a finite (3,) position, got {sensor!r}.")
  # The neighbour search runs in float32 around a local origin, so that large absolute coordinates
  # do not cost precision; the patches themselves are centred in float64 below.
  origin = np.round(cloud64.mean(axis=0)) if np.abs(cloud64).max() > 1e4 else np.zeros(3)
  cloud32 = jnp.asarray((cloud64 - origin).astype(np.float32))
  search = _neighbour_search(preset)
  order = patches_lib.scan_order(cloud.shape[0], preset, jax.random.key(seed))
  scanned = patches_lib.pad_cloud(cloud32[order])
  num = queries.shape[0]
  descriptors = np.empty((num, 32), np.float32)
  progress = _progress(num, f"SpinNet ({preset.name})")
  chunk = max(_SEARCH_CHUNK, batch_size)
  chunk -= chunk % batch_size
  all_counts = []
  try:
    for start in range(0, num, chunk):
      stop = min(start + chunk, num)
      local = jnp.asarray((queries64[start:stop] - origin).astype(np.float32))
      if stop - start < chunk:
        local = jnp.concatenate([local, jnp.repeat(local[:1], chunk - (stop - start), 0)])
      rows, counts = search(scanned, local)
      indices = np.asarray(jnp.where(rows == patches_lib.KEYPOINT_ROW, -1,
                                     order[jnp.maximum(rows, 0)]))[:stop - start]
      counts = np.asarray(counts)[:stop - start]
      if start == 0:
        _check_scale(cloud64, counts, preset)
      all_counts.append(counts)
      centre = queries64[start:stop]
      offsets = np.where((indices < 0)[..., None], 0.0,
                         cloud64[np.maximum(indices, 0)] - centre[:, None, :]).astype(np.float32)
      # The network sees keypoints only through the axis orientation: relative to the sensor.
      descriptors[start:stop] = _run_chunks(loaded, offsets, (centre - sensor64).astype(np.float32),
                                            batch_size, progress)
  finally:
    progress.close()
  out = _finish(descriptors, normalize, "keypoints")
  return jnp.asarray(out) if return_jax else out


_SEARCHES: dict = {}


def _neighbour_search(preset: Preset) -> Callable:
  if preset not in _SEARCHES:
    _SEARCHES[preset] = jax.jit(lambda scanned, k: patches_lib.neighbour_rows(scanned, k, preset))
  return _SEARCHES[preset]


def describe_patches(patches, *, model="3dmatch", normalize: bool = True,
                     batch_size: int | None = None):
  """SpinNet descriptors of ready patches whose LAST row is the keypoint.

  Args:
    patches: (B, n, 3) points in the sensor frame; n must equal the preset's points_per_patch
      for weight parity (other n work but change the statistics the network was trained on).
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    normalize: L2-normalise the descriptors.
    batch_size: patches per network call.

  Returns:
    (B, 32) float32 descriptors, numpy for numpy input, jax.Array for jax input.
  """
  return_jax = _is_jax(patches)
  arr = np.asarray(patches)
  if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] < 2:
    raise ValueError(f"patches must have shape (B, n, 3) with n >= 2 and the keypoint as the last "
                     f"row, got {arr.shape}.")
  if not np.isfinite(arr).all():
    raise ValueError("patches contain NaN or Inf; remove those points first.")
  loaded = model_lib.load_pretrained(model)
  if arr.shape[0] == 0:
    empty = np.zeros((0, 32), np.float32)
    return jnp.asarray(empty) if return_jax else empty
  arr = arr.astype(np.float32)
  keypoints = arr[:, -1, :]
  offsets = arr - keypoints[:, None, :]  # float32 subtraction, as the published model centres
  batch_size = batch_size or _default_batch_size()
  progress = _progress(arr.shape[0], f"SpinNet ({loaded.preset.name})")
  try:
    raw = _run_chunks(loaded, offsets, keypoints, min(batch_size, arr.shape[0]), progress)
  finally:
    progress.close()
  out = _finish(raw, normalize, "patches")
  return jnp.asarray(out) if return_jax else out


def cylindrical_volume(patches, preset: str | Preset = "3dmatch") -> jax.Array:
  """Cylindrical volumes (B, J, K, L, k_v, 3) of patches (B, n, 3) whose last row is the keypoint.

  Pure and jittable with a static preset; see `spinnet_jax.spatial_transformer`.
  """
  return spatial_transformer.cylindrical_volume(patches, get_preset(preset))


def make_describe_fn(model="3dmatch", *, normalize: bool = True, batch_size: int | None = None
                     ) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
  """A pure function `(points (N, 3), keypoints (K, 3), key) -> (K, 32)` descriptors.

  Usable under `jax.jit` and `jax.vmap`. Arithmetic is float32 throughout (centre large-offset
  clouds yourself first), the patch order is drawn from `key` for random-sampling presets, and
  patches are processed `batch_size` at a time with `lax.map` to bound memory.
  """
  loaded = model_lib.load_pretrained(model)
  preset = loaded.preset
  from flax import nnx  # pylint: disable=g-import-not-at-top
  graphdef, state = nnx.split(loaded.network)
  batch = batch_size or _default_batch_size()

  def describe_fn(points, keypoints, key):
    points = jnp.asarray(points, jnp.float32)
    keypoints = jnp.asarray(keypoints, jnp.float32)
    offsets, _ = patches_lib.extract_patches(points, keypoints, preset, key=key)
    network = nnx.merge(graphdef, state)

    def one(args):
      offset, keypoint = args
      volume = spatial_transformer.patch_volume(offset, keypoint, preset)
      return network(volume[None])[0]

    raw = jax.lax.map(one, (offsets, keypoints), batch_size=min(batch, max(keypoints.shape[0], 1)))
    return model_lib.normalize(raw) if normalize else raw

  return describe_fn
