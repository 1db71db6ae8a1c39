"""The clouds' side of a registration: keypoints, seeds, sensors and descriptors, each cloud once.

`Describer` describes a cloud with one loaded model (through the descriptor cache evaluate.py
uses, with `cache_dir`), or reads what `spinnet-describe` wrote; `cloud_seed` makes a cloud's
keypoints depend on the user's seed and the cloud itself, not on its place in a list. The
registration of two described clouds is `spinnet_jax.registration.pipeline`.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np

from spinnet_jax.errors import InputError
# The one cloud seed of every route (re-exported: register's callers and tests name it here).
from spinnet_jax.keypoints import cloud_seed  # noqa: F401


@dataclasses.dataclass(frozen=True)
class DescribedCloud:
  """One cloud, described once: its keypoints, descriptors and voxel-downsampled points."""

  points: np.ndarray
  keypoints: np.ndarray
  descriptors: np.ndarray
  down: np.ndarray
  seconds: float
  cached: bool = False


def keypoint_pair(keypoints, source: np.ndarray, target: np.ndarray,
                  seed: int) -> tuple[np.ndarray, np.ndarray]:
  """(source, target) keypoints from a spec string, "SRC_FILE,TGT_FILE" or a pair of arrays."""
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  if isinstance(keypoints, (str, keypoints_lib.KeypointSpec)):
    text = str(keypoints)
    if isinstance(keypoints, str) and "," in text:
      files = [s.strip() for s in text.split(",")]
      if len(files) != 2:
        raise InputError(f"keypoints {text!r}: give two files, 'SOURCE_FILE,TARGET_FILE'.")
      return (keypoints_lib.read_keypoint_file(files[0], source),
              keypoints_lib.read_keypoint_file(files[1], target))
    spec = keypoint_spec(keypoints)
    return (spec.sample(source, seed=cloud_seed(seed, source)),
            spec.sample(target, seed=cloud_seed(seed, target)))
  try:
    kp_source, kp_target = keypoints
  except (TypeError, ValueError):
    raise InputError("keypoints must be a spec string ('random:1000', 'voxel:0.05:1000', "
                     "'fps:1000') or a pair (source_keypoints, target_keypoints) of (K, 3) "
                     "arrays.") from None
  return np.asarray(kp_source, np.float64), np.asarray(kp_target, np.float64)


def keypoint_order(keypoints):
  """The `KeypointSpec.order` of a spec string or spec (whose counts are prefixes of one
  sequence per cloud), or None for files and arrays (the keypoints as given)."""
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  if isinstance(keypoints, keypoints_lib.KeypointSpec):
    return None if keypoints.method == "file" else keypoints.order
  if isinstance(keypoints, str) and "," not in keypoints:
    spec = keypoints_lib.parse_spec(keypoints)
    return None if spec.method == "file" else spec.order
  return None


def keypoint_spec(keypoints):
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  spec = keypoints if isinstance(keypoints, keypoints_lib.KeypointSpec) else \
      keypoints_lib.parse_spec(str(keypoints))
  if spec.method == "file":
    raise InputError(f"keypoints {str(keypoints)!r}: one file cannot hold the keypoints of two "
                     "clouds; give 'SOURCE_FILE,TARGET_FILE' or a method such as 'random:1000'.")
  return spec


def sensors(sensor) -> tuple[np.ndarray, np.ndarray]:
  """(source sensor, target sensor): None is the origin, one (3,) position is both, or (2, 3)."""
  if sensor is None:
    return np.zeros(3), np.zeros(3)
  array = np.asarray(sensor, np.float64)
  if array.shape == (3,):
    return array, array
  if array.shape == (2, 3):
    return array[0], array[1]
  raise InputError(f"sensor must be (x, y, z) for both clouds or ((x, y, z), (x, y, z)) for "
                   f"source and target, got shape {array.shape}.")


class Describer:
  """Describes clouds with one loaded model, through an optional on-disk descriptor cache."""

  def __init__(self, model, *, preset=None, batch_size=None, precision="float32",
               cache_dir=None):
    from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top (imports JAX)
        model as model_lib)
    from spinnet_jax.descriptor import network  # pylint: disable=g-import-not-at-top
    network.check_precision(precision)  # before any keypoint is drawn
    self.model = model_lib.load_pretrained(model, preset=preset)
    self.preset = self.model.preset
    self.voxel = self.preset.support_radius / 12  # 2.5 cm at 3DMatch's radius
    self.batch_size, self.precision = batch_size, precision
    self.patches_described = 0  # patches this describer computed (cache hits and prefixes: 0)
    from spinnet_jax.storage import backends  # pylint: disable=g-import-not-at-top
    from spinnet_jax.storage import descriptor_cache  # pylint: disable=g-import-not-at-top
    # On disk with cache_dir (evaluate.py's entries), else in memory: either way a cloud asked
    # for more keypoints of the same order describes only the new ones.
    self.cache = descriptor_cache.DescriptorCache(cache_dir, memory=cache_dir is None)
    self._backend = backends.spinnet_backend(self.model, batch_size=batch_size,
                                             precision=precision)

  def __call__(self, points: np.ndarray, keypoints: np.ndarray, seed: int,
               sensor: np.ndarray, order=None) -> DescribedCloud:
    """Describes one cloud; `order` (a `KeypointSpec.order`) lets the cache serve and extend one
    entry for every count of that order (None: these keypoints exactly)."""
    from spinnet_jax import api  # pylint: disable=g-import-not-at-top
    start = time.perf_counter()
    describe = lambda p, k, s: np.asarray(api.describe(
        p, k, model=self.model, seed=s, sensor=sensor, batch_size=self.batch_size,
        precision=self.precision))
    from spinnet_jax.storage import backends  # pylint: disable=g-import-not-at-top
    # The sensor changes the descriptors, so it is part of the cache key (none: evaluate.py's).
    where = "" if not np.any(sensor) else "|sensor=" + ",".join(f"{v:.9g}" for v in sensor)
    backend = backends.DescriptorBackend(
        identity=self._backend.identity + where, describe=describe, name="spinnet",
        preset=self.preset, precision=self.precision)
    hits, described = self.cache.hits, self.cache.described
    descriptors = self.cache.get_or_compute(backend, points, keypoints, seed, order=order)
    cached = self.cache.hits > hits
    self.patches_described += self.cache.described - described
    return DescribedCloud(points, keypoints, descriptors, self.downsample(points),
                          time.perf_counter() - start, cached)

  def downsample(self, points: np.ndarray) -> np.ndarray:
    """The cloud at the preset's voxel (radius / 12): what ICP and the verdict read."""
    from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
    return keypoints_lib.voxel_downsample(points, self.voxel)

  def stored(self, points: np.ndarray, path, keypoints=None, seed: int = 0) -> DescribedCloud:
    """A cloud whose keypoints and descriptors `spinnet-describe` wrote to `path` (verified).

    With `keypoints` (a spec of the sampling the file was described with, at any count up to
    the file's), the first rows of the file: files are nested as the keypoints are, so a file
    described at 5,000 serves `random:1000`. None takes every stored keypoint.
    """
    from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
    from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
    start = time.perf_counter()
    if not pathlib.Path(path).is_file():
      raise FileNotFoundError(f"{path}: no descriptor file (spinnet-describe CLOUD --output_dir "
                              "DIR writes DIR/<stem>.npz).")
    data = describe_many.read_descriptors(path)
    if (data["model"], data["preset"]) != (self.model.source, self.preset.name):
      raise InputError(f"{path} holds descriptors of model {data['model']} (preset "
                       f"{data['preset']}), not of {self.model.source} ({self.preset.name}): "
                       "describe again with this model, or register with that one.")
    kp, desc = np.asarray(data["keypoints"], np.float64), np.asarray(data["descriptors"])
    spec = None if keypoints is None else keypoint_spec(keypoints)
    stored_spec = str(data.get("keypoint_spec", ""))
    try:
      stored = keypoints_lib.parse_spec(stored_spec)
    except ValueError:
      stored = None
    if spec is not None and stored is not None and stored.method != "file":
      if stored.order != spec.order or str(data["seed"]) != str(seed):
        raise InputError(f"{path} holds keypoints {stored_spec} drawn with seed {data['seed']}; "
                         f"this registration asks for {spec} with seed {seed}: describe again "
                         f"with --keypoints {spec} --seed {seed}, or register with those.")
      wanted = spec.count
      if len(kp) < wanted:
        available = len(spec.sample(points, seed=keypoints_lib.cloud_seed(seed, points)))
        if len(kp) < available:
          raise InputError(f"{path} holds {len(kp)} keypoints ({stored_spec}); {spec} needs "
                           f"{min(wanted, available)}: rerun spinnet-describe with --keypoints "
                           f"{spec} (it describes only the {min(wanted, available) - len(kp)} "
                           "new ones).")
      kp, desc = kp[:wanted], desc[:wanted]
    return DescribedCloud(points, kp, desc, self.downsample(points),
                          time.perf_counter() - start, True)
