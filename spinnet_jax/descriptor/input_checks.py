"""Checks of what users pass to the descriptor API, with messages that say how to fix it.

Shape and dtype checks work on anything with a shape, tracers included, so they run at trace time
inside `jax.jit`; value checks (NaN, units, neighbours) need concrete arrays and run only on the
eager path.
"""

from __future__ import annotations

import logging
import math

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.errors import OptionError, ScaleError, ShapeError
from spinnet_jax.descriptor.presets import Preset

logger = logging.getLogger(__name__)

# A scene a preset is made for spans roughly this many support radii (a 3DMatch fragment of ~3 m
# at R = 0.3 m); unit hints pick the factor that lands nearest it on a log scale. The boundary
# between centimetres and millimetres is then a span of 3,160 radii: 950 units at R = 0.3 (a 5 m
# room in cm spans ~770, a 1.4 m scan in mm 1,400). Depth cameras write millimetres far more often
# than anything writes centimetres, hence the small value; it misreads a 100 m KITTI scan in
# centimetres (5,000 radii at R = 2) as millimetres.
_TYPICAL_SPAN_IN_RADII = 10.0
# A cloud spanning more radii than this, or fewer than two (one patch diameter), gets a hint.
_LARGE_SPAN_IN_RADII = 300.0
_SMALL_SPAN_IN_RADII = 2.0
# Units a metre preset may be given by mistake on a too-large cloud: factor to metres, name.
_TOO_LARGE_UNITS = ((100.0, "centimetres"), (1000.0, "millimetres"))


def check_shape(x, what: str, *, rows: str = "N") -> None:
  """Raises unless `x` has shape (rows, 3); works on tracers (shape only)."""
  shape = getattr(x, "shape", None)
  if shape is None:
    return
  if len(shape) != 2 or shape[1] != 3:
    raise ShapeError(f"{what} must have shape ({rows}, 3), got {tuple(shape)}. Pass xyz columns "
                     "only (drop colours, normals or intensity).")


def check_key(key) -> None:
  """Raises unless `key` is a PRNG key (`jax.random.key`) or a legacy uint32 (2,) key."""
  dtype = getattr(key, "dtype", None)
  shape = getattr(key, "shape", None)
  if dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key) and shape == ():
    return
  if dtype == np.uint32 and shape == (2,):
    return
  raise TypeError(f"key must be one PRNG key such as jax.random.key(0), got "
                  f"{type(key).__name__} of dtype {dtype} and shape {shape}.")


def check_batch_size(batch_size) -> None:
  if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) \
      or batch_size < 1:
    raise OptionError(f"batch_size must be a positive integer (patches per network call), got "
                     f"{batch_size!r}; leave it unset for the default.")


def warn_low_precision(*arrays) -> None:
  """float16 coordinates lose precision before any of our float32 arithmetic can help."""
  if any(getattr(a, "dtype", None) == np.float16 for a in arrays):
    logger.warning("float16 coordinates cost descriptor precision (min cosine 0.9958 against "
                   "float64 on a 3DMatch fragment); pass float32 or float64 arrays.")


def as_points(x, what: str, *, allow_empty: bool = False) -> np.ndarray:
  """A concrete (N, 3) numeric array without NaN or Inf, or a clear error."""
  try:
    arr = np.asarray(x)
  except Exception as e:  # pylint: disable=broad-except
    raise TypeError(f"{what} must be an array of shape (N, 3), got {type(x).__name__}.") from e
  if allow_empty and arr.size == 0 and arr.ndim <= 2:
    arr = arr.reshape(0, 3)  # [] and np.zeros((0, 3)) mean the same: no keypoints
  check_shape(arr, what)
  if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
    raise TypeError(f"{what} must be numeric, got dtype {arr.dtype}.")
  if arr.shape[0] == 0 and not allow_empty:
    raise ShapeError(f"{what} is empty (shape {arr.shape}); give at least one point.")
  bad = ~np.isfinite(arr).all(axis=1)
  if bad.any():
    rows = np.flatnonzero(bad)
    raise ShapeError(f"{what} has {rows.size} rows with NaN or Inf (first rows: "
                     f"{rows[:5].tolist()}); remove them before describing.")
  return arr


def cloud_extent(points: np.ndarray) -> float:
  """The diagonal of the cloud's bounding box, in its own units."""
  return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def scale_hint(extent: float, support_radius: float, what: str = "cloud") -> str:
  """A sentence when a cloud spanning `extent` does not fit `support_radius`, else ''.

  It names the likely unit mistake and how to fix it: centimetres or millimetres for a cloud
  spanning more than 300 radii (whichever brings it nearest a typical scene), kilometres for one
  under two radii (a patch diameter), and the other preset that may fit instead. `describe`
  appends it to its unit errors and warnings, `spinnet-register` warns with it up front.
  """
  span = extent / support_radius
  if span > _LARGE_SPAN_IN_RADII:
    factor, unit = min(_TOO_LARGE_UNITS, key=lambda unit: abs(
        math.log(span / unit[0] / _TYPICAL_SPAN_IN_RADII)))
    return (f"The {what} spans {extent:.4g} units, {span:.0f} support radii "
            f"({support_radius:g} m); this looks like {unit}: divide the coordinates by "
            f"{factor:g} (spinnet-register and evaluate.py: --scale {1 / factor:g}), or "
            "choose a preset for larger scenes (such as kitti).")
  if span < _SMALL_SPAN_IN_RADII:
    return (f"The {what} spans only {extent:.4g} units, under two support radii "
            f"({support_radius:g} m): every patch holds the whole cloud. If it is in kilometres: "
            "multiply the coordinates by 1000; for small objects use a preset with a smaller "
            "radius.")
  return ""


def check_scale(points: np.ndarray, counts: np.ndarray, preset: Preset) -> None:
  """Stops or warns about clouds whose units do not fit the preset, and about lonely keypoints.

  One rule per keypoint, whatever the other keypoints of the call: a keypoint without a
  neighbour within the support radius (count <= 1: at most itself) gets a warning and a finite
  descriptor of a patch holding only the keypoint, unless the cloud's own size says its units
  are wrong for the preset (`scale_hint`), in which case it is a `ScaleError` naming the fix.
  Both conditions are properties of the cloud and of that keypoint, so a keypoint gives the same
  outcome alone, among others, or in any chunk of a longer list.

  Args:
    points: the whole (N, 3) cloud.
    counts: (K,) neighbours within the support radius of every keypoint of the call.
    preset: the geometry the descriptors are computed with.
  """
  extent = cloud_extent(points)
  hint = scale_hint(extent, preset.support_radius)
  lonely = counts <= 1
  if lonely.any() and hint:
    raise ScaleError(
        f"{int(lonely.sum())} of {counts.size} keypoints (rows "
        f"{np.flatnonzero(lonely)[:5].tolist()}...) have no neighbour within the support radius "
        f"{preset.support_radius} of preset {preset.name!r}, and the cloud's size does not fit "
        f"it. {hint}")
  if hint and extent < _SMALL_SPAN_IN_RADII * preset.support_radius:
    logger.warning("Descriptors of this cloud carry little information for preset %r. %s",
                   preset.name, hint)
  elif hint and float(np.median(counts)) < 0.05 * preset.points_per_patch:
    logger.warning("Median neighbour count %.0f is low for preset %r. %s",
                   float(np.median(counts)), preset.name, hint)
  if lonely.any():
    logger.warning("%d of %d keypoints have no neighbour within %.3g (rows %s...); their patches "
                   "hold only the keypoint and their descriptors carry no information. Check "
                   "that the keypoints lie on the cloud.", int(lonely.sum()), counts.size,
                   preset.support_radius, np.flatnonzero(lonely)[:5].tolist())
