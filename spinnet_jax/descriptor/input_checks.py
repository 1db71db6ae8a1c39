"""Checks of what users pass to the descriptor API, with messages that say how to fix it.

Shape and dtype checks work on anything with a shape, tracers included, so they run at trace time
inside `jax.jit`; value checks (NaN, units, neighbours) need concrete arrays and run only on the
eager path.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.errors import OptionError, ScaleError, ShapeError
from spinnet_jax.descriptor.presets import PRESETS, Preset

logger = logging.getLogger(__name__)

# Whether a cloud's units fit a preset is read from its point spacing, which a crop or a larger
# scene leaves alone and a unit changes by the unit's factor: the median distance from a point to
# its nearest neighbour, in the cloud thinned to one point per voxel of a tenth of the support
# radius (so that duplicate points and over-dense scan lines do not hide the spacing elsewhere).
# Measured at their presets it is 0.03-0.12 support radii: 3DMatch fragments (full resolution and
# 2.5 cm) 0.045-0.066, the KITTI scans 0.070 (0.12 at the 3dmatch radius), a Stanford bunny scan
# 0.042, the synthetic rooms and LiDAR scenes 0.07-0.08. Above a third of a radius a patch on a
# surface holds about pi * 3^2 = 28 points or fewer of the 2048 it samples, and the cloud gets a
# hint; above one radius (a patch holds about 3) a keypoint without neighbours stops `describe`.
_THINNING = 10.0
_SPARSE_SPACING_IN_RADII = 1 / 3
_UNFIT_SPACING_IN_RADII = 1.0
# A cloud under two support radii (one patch diameter) across gets a hint too.
_SMALL_SPAN_IN_RADII = 2.0
# The units a hint offers for a cloud in the wrong one (--units name, metres per unit, words),
# the nearest to the metre first.
_HINT_UNITS = (("ft", 0.3048, "feet"), ("cm", 0.01, "centimetres"),
               ("mm", 0.001, "millimetres"))
# The presets a hint offers for sparser data (the two cross-data-set ones are for experiments).
_HINT_PRESETS = ("3dmatch", "eth", "kitti")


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


def point_spacing(points: np.ndarray, voxel: float, sample: int = 20_000) -> float:
  """The median nearest-neighbour distance of the cloud thinned to one point per `voxel`.

  Measured from up to `sample` thinned points (a seeded draw, so the same cloud gives the same
  value) to their nearest other thinned point, in the cloud's units; inf for a cloud of one voxel.
  """
  from scipy import spatial  # pylint: disable=g-import-not-at-top  (installed with jax)
  from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top
  points = np.asarray(points, np.float64)
  thinned = points[keypoints.voxel_rows(points, voxel)]
  if len(thinned) < 2:
    return math.inf
  rng = np.random.default_rng(0)
  queries = thinned if len(thinned) <= sample else thinned[rng.choice(len(thinned), sample,
                                                                      replace=False)]
  distances, _ = spatial.cKDTree(thinned).query(queries, k=2)
  return float(np.median(distances[:, 1]))


@dataclasses.dataclass(frozen=True)
class CloudScale:
  """What the unit check measured on a cloud, in the cloud's units.

  Attributes:
    extent: the diagonal of its bounding box.
    spacing: `point_spacing` at `voxel`.
    voxel: the thinning voxel, a tenth of the support radius.
    support_radius: the preset's radius the cloud is checked against (metres).
  """

  extent: float
  spacing: float
  voxel: float
  support_radius: float

  @property
  def spacing_in_radii(self) -> float:
    return self.spacing / self.support_radius

  @property
  def small(self) -> bool:
    """Under two support radii across: every patch holds the whole cloud."""
    return self.extent < _SMALL_SPAN_IN_RADII * self.support_radius

  @property
  def sparse(self) -> bool:
    """Points more than a third of a support radius apart: patches hold a few points."""
    return not self.small and self.spacing_in_radii > _SPARSE_SPACING_IN_RADII

  @property
  def unfit(self) -> bool:
    """Small, or points more than a support radius apart: the units cannot be right."""
    return self.small or self.spacing_in_radii > _UNFIT_SPACING_IN_RADII


def measure_scale(points: np.ndarray, support_radius: float) -> CloudScale:
  """The extent and point spacing of a cloud, against a preset's support radius."""
  points = np.asarray(points, np.float64)
  extent = cloud_extent(points)
  voxel = support_radius / _THINNING
  # A cloud under two radii across gets the extent's hint: its spacing is not needed.
  spacing = (math.nan if extent < _SMALL_SPAN_IN_RADII * support_radius
             else point_spacing(points, voxel))
  return CloudScale(extent, spacing, voxel, float(support_radius))


def scale_hint(points, preset: "Preset | float", what: str = "cloud",
               units: Optional[str] = None, scale: Optional[CloudScale] = None) -> str:
  """A sentence when a cloud's point spacing or size does not fit a preset, else ''.

  It says what was measured and what to pass. A cloud whose points are more than a third of a
  support radius apart (`point_spacing`, median of the thinned cloud) is either in a unit smaller
  than the metre or too sparse for the preset: the hint names each unit that would bring the
  spacing within reach of a preset (millimetres, centimetres, feet, with the --units to pass) and
  the presets for larger scenes that fit the spacing in metres. A cloud under two radii across
  gets the kilometre and smaller-preset hint.

  Args:
    points: (N, 3) the cloud, in metres as far as the caller knows.
    preset: the `Preset` (or its support radius in metres) the cloud is checked against.
    what: how the cloud is named ("source scan_1.las").
    units: what the user gave to convert the cloud (e.g. "--units ft" or "--scale 0.3048"): the
      cloud is then in metres and the hint offers presets, not units. None: nothing was given.
    scale: the `measure_scale` of `points` when the caller has it already.
  """
  radius = preset.support_radius if isinstance(preset, Preset) else float(preset)
  name = f" of preset {preset.name}" if isinstance(preset, Preset) else ""
  scale = scale or measure_scale(points, radius)
  unit = "m" if units else "units"
  if scale.small:
    fix = ("" if units else "If it is in kilometres: multiply the coordinates by 1000; ")
    return (f"The {what} spans only {scale.extent:.4g} {unit}{_given(units)}, under two support "
            f"radii ({radius:g} m): every patch holds the whole cloud. {fix}for small objects "
            "use a preset with a smaller radius.")
  if not scale.sparse:
    return ""
  text = (f"The {what}'s points are {scale.spacing:.3g} {unit} apart{_given(units)} (the median "
          f"nearest-neighbour spacing of the cloud thinned to one point per voxel of "
          f"{scale.voxel:.3g} {unit}), {scale.spacing_in_radii:.2g} support radii{name} "
          f"(R = {radius:g} m): its patches would hold only a few points.")
  options = []
  if not units:
    # The spacing says which units would fit, not which one is right (a cloud dense enough in
    # one unit is dense enough in any smaller one): every fitting unit, in a fixed order.
    for key, metres, words in _HINT_UNITS:
      fit = _fit(points, metres, [radius] + _larger_radii(radius))
      if fit is not None:
        options.append(_unit_option(key, metres, words, fit, radius))
  larger = [r for r in _larger_radii(radius) if _fit(points, 1.0, [r]) is not None]
  if options:
    text += " If the file is not in metres, give its unit: " + "; ".join(options) + "."
  if larger:
    names = [_PRESET_OF_RADIUS[r] for r in larger]
    text += (" If it is in metres, c" if not units else " C") + (
        "hoose a preset for larger scenes: " +
        ", ".join(f"{n} (R = {r:g} m)" for n, r in zip(names, larger)) +
        f" (--preset {names[0]}, or --model {names[0]}).")
  elif not options:
    text += " No preset's radius fits points this far apart: check the units."
  return text


def _given(units: Optional[str]) -> str:
  return f" after {units}" if units else ""


_PRESET_OF_RADIUS = {PRESETS[n].support_radius: n for n in _HINT_PRESETS}


def _larger_radii(radius: float) -> list[float]:
  """The offered presets' radii above `radius`, smallest first."""
  return sorted(r for r in _PRESET_OF_RADIUS if r > radius)


def _fit(points: np.ndarray, metres: float, radii: list[float]) -> Optional[float]:
  """The first of `radii` the cloud fits once multiplied by `metres`, its spacing measured as
  for that radius (thinned at a tenth of it); None if none fits."""
  for radius in radii:
    spacing = point_spacing(points, radius / _THINNING / metres) * metres
    if spacing <= _SPARSE_SPACING_IN_RADII * radius:
      return radius
  return None


def _unit_option(key: str, metres: float, words: str, fitted: float, radius: float) -> str:
  change = (f"divide the coordinates by {1 / metres:g}" if 1 / metres == round(1 / metres)
            else f"multiply the coordinates by {metres:g}")
  us = " or --units us-ft for US survey feet" if key == "ft" else ""
  then = "" if fitted == radius else f", with preset {_PRESET_OF_RADIUS[fitted]}"
  return f"{words}: {change} (--units {key}{us}, or --scale {metres:g}){then}"


def check_scale(points: np.ndarray, counts: np.ndarray, preset: Preset) -> None:
  """Stops or warns about clouds whose units do not fit the preset, and about lonely keypoints.

  One rule per keypoint, whatever the other keypoints of the call: a keypoint without a
  neighbour within the support radius (count <= 1: at most itself) gets a warning and a finite
  descriptor of a patch holding only the keypoint, unless the cloud's own spacing or size says
  its units cannot be right for the preset (`CloudScale.unfit`: points more than a support radius
  apart, or a cloud under two radii across), in which case it is a `ScaleError` naming the fix
  (`scale_hint`). Both conditions are properties of the cloud and of that keypoint, so a keypoint
  gives the same outcome alone, among others, or in any chunk of a longer list.

  Args:
    points: the whole (N, 3) cloud.
    counts: (K,) neighbours within the support radius of every keypoint of the call.
    preset: the geometry the descriptors are computed with.
  """
  scale = measure_scale(points, preset.support_radius)
  hint = scale_hint(points, preset, scale=scale)
  lonely = counts <= 1
  if lonely.any() and hint and scale.unfit:
    raise ScaleError(
        f"{int(lonely.sum())} of {counts.size} keypoints (rows "
        f"{np.flatnonzero(lonely)[:5].tolist()}...) have no neighbour within the support radius "
        f"{preset.support_radius} of preset {preset.name!r}, and the cloud does not fit it. "
        f"{hint}")
  if hint and scale.small:
    logger.warning("Descriptors of this cloud carry little information for preset %r. %s",
                   preset.name, hint)
  elif hint and float(np.median(counts)) < 0.05 * preset.points_per_patch:
    logger.warning("Median neighbour count %.0f is low for preset %r. %s",
                   float(np.median(counts)), preset.name, hint)
  # A keypoint that is a point of the cloud counts itself (distance 0): a count of 1 is a point
  # the package drew (or a keypoint file named) that stands alone, a count of 0 one off the cloud.
  isolated, off = counts == 1, counts == 0
  if isolated.any():
    logger.warning("%d of %d keypoints have no neighbour within %.3g but themselves (rows "
                   "%s...): isolated points of the cloud, such as stray returns or the sparse "
                   "edge of a scan. Their patches hold only the keypoint, so their descriptors "
                   "are uninformative and rarely match: those keypoints add nothing to a "
                   "registration (more keypoints, or a larger radius, make up for them).",
                   int(isolated.sum()), counts.size, preset.support_radius,
                   np.flatnonzero(isolated)[:5].tolist())
  if off.any():
    logger.warning("%d of %d keypoints have no neighbour within %.3g (rows %s...) and are no "
                   "point of the cloud; their patches hold only the keypoint and their "
                   "descriptors carry no information. Check that the keypoints lie on the cloud "
                   "(in its frame and units).", int(off.sum()), counts.size,
                   preset.support_radius, np.flatnonzero(off)[:5].tolist())
