"""How keypoints are chosen: a seeded random draw, one per voxel, or farthest point sampling.

`sample_keypoints` is the one implementation that the benchmarks (where they ship no keypoint
files), `evaluate.py --keypoints`, `spinnet-describe`, `spinnet-register` and
`spinnet_jax.register` use. Every method is nested: the first K keypoints of a count are the K of
a smaller count (one seeded order per cloud), so 250 keypoints are part of 1,000 and a cloud
described at 250 needs only the 750 new patches at 1,000. `cloud_seed` is the seed every route
draws a cloud's keypoints and patches from: the user's seed and the cloud's own points. `random` is
the paper's choice (5000 random points per 3DMatch fragment); `voxel` spreads keypoints evenly over
the surface whatever the scan density; `fps` gives the widest spread at a higher cost (a jitted
loop of `count` passes over the cloud). `parse_spec` reads the command-line form
(`random:5000`, `voxel:0.05:5000`, `fps:5000`) and `read_keypoint_file` a file of indices or
coordinates.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import pathlib
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.errors import InputError

METHODS = ("random", "voxel", "fps")
# The verdict probability that ends an adaptive registration's rounds. Chosen on the nested
# benchmark's rows (benchmarks/evaluation/adaptive.py --stop, docs/evaluation.md, "Anytime
# registration"; the six staged scenes, each judged by a verdict fitted as the shipped one is on
# the other five, its free-space stage included; the stop itself chosen on them): at 0.97 SC2's
# adaptive 250:1,000 is within 0.9 and 0.0 points of fixed 1,000's RR on 3DMatch and 3DLoMatch
# with 48 % and 84 % of its patches. 0.97 is the only stop tried where both hold (0.975: 50.2 %
# of the patches; 0.96: 1.2 points short). The stage caps how sure a registration reads, so the
# stop moved down from 0.985, chosen with the first stage alone. Lower stops end on 250-keypoint
# estimates that ICP makes right (the verdict's label) but the benchmark, which scores the
# unrefined estimate, does not: at 0.9, 2.2 and 2.8 points short.
ADAPTIVE_STOP = 0.97
SPEC_HELP = ("random:COUNT, voxel:VOXEL_SIZE:COUNT (metres), fps:COUNT, adaptive:START:CAP[:STOP] "
             "(registration: random keypoints, doubled from START up to CAP until the verdict's "
             f"probability reaches STOP, default {ADAPTIVE_STOP}), or a file of keypoint indices "
             "(one integer a line) or coordinates (x y z a line; .txt, .npy)")


@dataclasses.dataclass(frozen=True)
class KeypointSpec:
  """A parsed `--keypoints` value: a sampling method with its count, or a file."""

  method: str
  count: int = 0
  voxel_size: Optional[float] = None
  path: Optional[str] = None
  start: int = 0  # "adaptive": the first round's count (`count` is the cap)
  stop: float = ADAPTIVE_STOP  # "adaptive": the verdict probability that ends the rounds

  def sample(self, points: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """The keypoints of `points` this spec names ("adaptive": all `count` it may use)."""
    if self.method == "file":
      return read_keypoint_file(self.path, points)
    method = "random" if self.method == "adaptive" else self.method
    return sample_keypoints(points, self.count, method, seed=seed, voxel_size=self.voxel_size)

  @property
  def rounds(self) -> tuple[int, ...]:
    """The counts an adaptive registration tries: start, doubled, ..., the cap (else `count`)."""
    if self.method != "adaptive":
      return (self.count,)
    counts, k = [], self.start
    while k < self.count:
      counts.append(k)
      k *= 2
    return tuple(counts + [self.count])

  @property
  def order(self) -> str:
    """What decides the keypoints' order apart from the seed and the cloud (the count does not):
    two specs of one order name prefixes of the same sequence (`random:250` of `random:1000`)."""
    if self.method == "file":
      return f"file:{self.path}"
    if self.method == "adaptive":
      return "random"  # the rounds are prefixes of one random order
    return f"voxel:{self.voxel_size:.9g}" if self.method == "voxel" else self.method

  def __str__(self) -> str:
    if self.method == "file":
      return str(self.path)
    if self.method == "voxel":
      return f"voxel:{self.voxel_size:g}:{self.count}"
    if self.method == "adaptive":
      stop = "" if self.stop == ADAPTIVE_STOP else f":{self.stop:g}"
      return f"adaptive:{self.start}:{self.count}{stop}"
    return f"{self.method}:{self.count}"


def sample_keypoints(points: np.ndarray, count: int, method: str = "random", *, seed: int = 0,
                     voxel_size: Optional[float] = None) -> np.ndarray:
  """Chooses `count` keypoints among the points of a cloud.

  Args:
    points: (N, 3) cloud.
    count: keypoints wanted; a cloud with fewer candidates gives all of them.
    method: "random" (distinct points drawn uniformly, the paper's choice), "voxel" (the first
      point of each voxel of `voxel_size`, then `count` of those at random: even coverage whatever
      the scan density) or "fps" (farthest point sampling from a random first point).
    seed: seeds the draw (the first point for fps).
    voxel_size: voxel edge for "voxel", in the cloud's units.

  Returns:
    (min(count, candidates), 3) points of the cloud in their original dtype, in draw order:
    every method is nested, the result for a smaller count being the first rows of this one
    (same points, seed and method). Before 0.2 "random" and "voxel" drew a fresh subset per
    count and returned it in row order (docs/api.md, "Keypoints").

  Raises:
    ValueError: an unknown method, a negative count, or "voxel" without a positive voxel_size.
  """
  return np.asarray(points)[keypoint_indices(points, count, method, seed=seed,
                                             voxel_size=voxel_size)]


def keypoint_indices(points: np.ndarray, count: int, method: str = "random", *, seed: int = 0,
                     voxel_size: Optional[float] = None) -> np.ndarray:
  """The row indices `sample_keypoints` picks (same arguments)."""
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] != 3:
    raise InputError(f"points must have shape (N, 3), got {points.shape}.")
  if int(count) < 0:
    raise InputError(f"count must be >= 0, got {count}.")
  if method not in METHODS:
    raise InputError(f"Unknown keypoint method {method!r}; choose one of {', '.join(METHODS)}.")
  count = int(count)
  rng = np.random.default_rng(seed)
  if method == "random":
    # One seeded permutation of the rows, of which a count is a prefix.
    return rng.permutation(len(points))[:count].astype(np.int64)
  if method == "voxel":
    if voxel_size is None or not voxel_size > 0:
      raise InputError(f"method 'voxel' needs a positive voxel_size, got {voxel_size!r} "
                       "(e.g. voxel_size=0.05 for 5 cm in a cloud in metres).")
    candidates = voxel_rows(points, voxel_size)
    return candidates[rng.permutation(len(candidates))[:count]].astype(np.int64)
  take = min(count, len(points))
  if take == 0:
    return np.zeros(0, np.int64)
  # Centred in float64 before the float32 cast, so that UTM-sized coordinates keep their spacing.
  local = (points - points.mean(axis=0, dtype=np.float64)).astype(np.float32)
  start = int(rng.integers(len(points)))
  return np.asarray(_farthest_point_sampling(local, start, take)).astype(np.int64)


def voxel_rows(points: np.ndarray, voxel_size: float) -> np.ndarray:
  """The first row of each occupied voxel of edge `voxel_size`, in row order (int64)."""
  points = np.asarray(points)
  if len(points) == 0:
    return np.zeros(0, np.int64)
  grid = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
  span = grid.max(axis=0) + 1
  if float(np.prod(span.astype(np.float64))) < 2.0**62:  # one integer key per voxel: a fast sort
    keys = (grid[:, 0] * span[1] + grid[:, 1]) * span[2] + grid[:, 2]
    _, first = np.unique(keys, return_index=True)
  else:
    _, first = np.unique(grid, axis=0, return_index=True)
  return np.sort(first).astype(np.int64)


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
  """The cloud thinned to the first point of each voxel, in row order: what ICP and the verdict
  read (`register` and the evaluation alike, at the preset's radius / 12)."""
  if not voxel_size > 0:
    raise InputError(f"voxel_size must be positive, got {voxel_size!r}.")
  return np.asarray(points)[voxel_rows(points, voxel_size)]


def cloud_seed(seed: int, points: np.ndarray) -> int:
  """The keypoint and patch seed of one cloud: the user's seed and the cloud's own points.

  Every route draws a cloud's keypoints and its patches from this seed (`register`,
  `register_many`, `describe_files` / `spinnet-describe`, `evaluate.py`), so a cloud gets the same
  keypoints and descriptors alone or as one of many, whatever its place in a list, and describing
  first then registering from the files gives what registering directly gives; two different
  clouds draw independently.
  """
  digest = hashlib.sha256(np.ascontiguousarray(points, np.float64).tobytes()).digest()
  return (int(seed) * 1_000_003 + int.from_bytes(digest[:4], "little")) % (2**32)


@functools.partial(jax.jit, static_argnums=(2,))
def _farthest_point_sampling(points, start, count: int):
  """Indices of `count` points, each the farthest from those already chosen (one jitted loop)."""

  def step(i, state):
    chosen, nearest = state
    last = points[chosen[i - 1]]
    nearest = jnp.minimum(nearest, jnp.sum((points - last) ** 2, axis=1))
    return chosen.at[i].set(jnp.argmax(nearest).astype(jnp.int32)), nearest

  chosen = jnp.zeros(count, jnp.int32).at[0].set(start)
  nearest = jnp.full(points.shape[0], jnp.inf, points.dtype)
  chosen, _ = jax.lax.fori_loop(1, count, step, (chosen, nearest))
  return chosen


def parse_spec(spec: str) -> KeypointSpec:
  """Reads `random:5000`, `voxel:0.05:5000`, `fps:5000` or a file path into a KeypointSpec.

  Raises:
    ValueError: the text is neither a method spec nor an existing file; the message gives the forms.
  """
  text = str(spec).strip()
  parts = text.split(":")
  if parts[0] == "adaptive":
    try:
      start, cap = int(parts[1]), int(parts[2])
      stop = float(parts[3]) if len(parts) == 4 else ADAPTIVE_STOP
      if len(parts) not in (3, 4) or not 3 <= start <= cap or not 0.0 < stop < 1.0:
        raise ValueError
    except (ValueError, IndexError):
      raise InputError(f"Cannot read keypoints {text!r}: adaptive keypoints are "
                       "adaptive:START:CAP[:STOP] with 3 <= START <= CAP and 0 < STOP < 1 (the "
                       "verdict probability that ends the rounds, default "
                       f"{ADAPTIVE_STOP}), e.g. adaptive:250:2000.") from None
    return KeypointSpec("adaptive", cap, start=start, stop=stop)
  if parts[0] in METHODS:
    try:
      if parts[0] == "voxel":
        if len(parts) != 3:
          raise ValueError
        size, count = float(parts[1]), int(parts[2])
        if not size > 0:
          raise ValueError
        return KeypointSpec("voxel", count, voxel_size=size)
      if len(parts) != 2:
        raise ValueError
      return KeypointSpec(parts[0], int(parts[1]))
    except ValueError:
      raise InputError(f"Cannot read keypoints {text!r}: expected {SPEC_HELP}.") from None
  if not os.path.isfile(text):
    raise InputError(f"Keypoints {text!r} is neither a method nor an existing file: expected "
                     f"{SPEC_HELP}.")
  return KeypointSpec("file", path=text)


def read_keypoint_file(path, points: np.ndarray) -> np.ndarray:
  """Keypoints from a file: indices into `points` (one integer a line) or (K, 3) coordinates.

  Text files (.txt, .csv, .log and others) are read with numpy; .npy holds the array itself.

  Raises:
    ValueError: the file holds neither layout, or an index is out of range.
  """
  path = pathlib.Path(path)
  try:
    if path.suffix == ".npy":
      array = np.load(path, allow_pickle=False)
    else:
      array = np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, ndmin=1)
  except (OSError, ValueError) as e:
    raise InputError(f"{path}: could not read keypoints ({e}); expected {SPEC_HELP}.") from e
  if array.ndim == 1 or (array.ndim == 2 and array.shape[1] == 1):
    indices = array.reshape(-1)
    if indices.size and not np.all(indices == np.round(indices)):
      raise InputError(f"{path}: one column of non-integers; keypoint indices must be integers.")
    indices = indices.astype(np.int64)
    bad = indices[(indices < 0) | (indices >= len(points))]
    if bad.size:
      raise InputError(f"{path}: keypoint index {bad[0]} is out of range for a cloud of "
                       f"{len(points)} points.")
    return np.asarray(points)[indices]
  if array.ndim == 2 and array.shape[1] == 3:
    return array.astype(np.float64)
  raise InputError(f"{path}: found an array of shape {array.shape}; expected {SPEC_HELP}.")
