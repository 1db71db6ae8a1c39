"""Describing whole sets of clouds into a folder: one `<name>.npz` per cloud, resumable, sharded.

`describe_files(inputs, output_dir, ...)` takes cloud files, globs, list files (a `.txt`/`.lst`
of paths, one a line) or a data set's fragments (`dataset_inputs`). Each cloud gets
`output_dir/<stem>.npz` with

  keypoints (K, 3) float64, descriptors (K, 32) float32, and the metadata: source, model,
  preset, keypoints (the spec), seed, precision, scale, units, spinnet_jax_version, checksum

(`scale`: what the cloud's coordinates were multiplied by, metres per file unit, so that the
keypoints are in metres; `units`: the files' unit it converts, "m" when nothing converted them)
written atomically (a temporary file, then a rename), so a killed run leaves whole files only.
A cloud whose file is already there is skipped only when it verifies: every field present, the
same model, preset, keypoint spec, seed, precision, scale and source, shapes that agree, finite
values and the recorded checksum of both arrays (files of earlier releases, without scale and
units, count as unconverted); anything else is described again, except that a file of the same
sampling method at another count is grown (describing only the new keypoints) or, if it holds
more, kept. Keypoints and patches are drawn with each cloud's own seed
(`keypoints.cloud_seed`), as `register` draws them. In a job of several
processes (`spinnet_jax.distributed`) each process takes every N-th cloud of the sorted list, so
the folder ends up with exactly the files one process would write, each computed the same way.
Nothing here starts processes or changes the process: entry points do that.
"""

from __future__ import annotations

import dataclasses
import glob
import logging
import os
import pathlib
import time
import zipfile
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from spinnet_jax import distributed
from spinnet_jax.storage import descriptor_files, io
from spinnet_jax import keypoints as keypoints_lib
from spinnet_jax.errors import InputError
from spinnet_jax.progress import progress_bar

logger = logging.getLogger(__name__)

LIST_SUFFIXES = (".txt", ".lst", ".list")
_FIELDS = ("keypoints", "descriptors", "source", "model", "preset", "keypoint_spec", "seed",
           "precision", "spinnet_jax_version", "checksum")


@dataclasses.dataclass(frozen=True)
class CloudInput:
  """One cloud to describe: its output `name`, where it comes from, and how to read it."""
  name: str
  source: str
  load: Callable[[], np.ndarray]


@dataclasses.dataclass
class DescribeFilesResult:
  """What this process did: the files it wrote and the ones it found done (its share only)."""
  written: list[pathlib.Path]
  skipped: list[pathlib.Path]
  share: int
  total: int
  seconds: float
  described: int = 0  # patches described by this call (a grown file counts its new rows only)


def _expand(text: str) -> list[pathlib.Path]:
  if any(c in text for c in "*?["):
    found = sorted(glob.glob(text, recursive=True))
    if not found:
      raise FileNotFoundError(f"{text}: the pattern matches no file.")
    return [pathlib.Path(p) for p in found]
  path = pathlib.Path(text)
  if not path.exists():
    raise FileNotFoundError(f"{text}: no such cloud file, glob or list file.")
  if path.suffix.lower() in LIST_SUFFIXES:
    lines = [line.strip() for line in path.read_text().splitlines()]
    # Relative entries are relative to the list file, so a list travels with its data.
    return [p for line in lines if line and not line.startswith("#")
            for p in _expand(line if os.path.isabs(line) else str(path.parent / line))]
  if path.is_dir():
    raise IsADirectoryError(f"{text} is a folder: give its clouds as a glob, e.g. "
                            f"'{path}/*.ply' (quoted), or a list file.")
  return [path]


def _unique_names(paths: Sequence[pathlib.Path]) -> list[str]:
  """Each file's stem; where stems repeat (3DMatch's cloud_bin_0 in every scene), the
  folder names above it are prefixed until the names differ (`scene-cloud_bin_0`)."""
  names = [p.stem for p in paths]
  depth = 0
  while len(set(names)) < len(names):
    depth += 1
    if depth > max(len(p.parts) for p in paths):
      raise InputError("two inputs are the same file: " + ", ".join(
          sorted({str(p) for p, n in zip(paths, names) if names.count(n) > 1})[:4]))
    counts = {n: names.count(n) for n in names}
    names = ["-".join(p.resolve().parts[-1 - depth:-1] + (p.stem,)) if counts[n] > 1 else n
             for p, n in zip(paths, names)]
  return names


def file_inputs(inputs: Iterable[str | os.PathLike]) -> list[CloudInput]:
  """CloudInputs of files, globs and list files (every format `spinnet_jax.io` reads)."""
  paths = list(dict.fromkeys(p.resolve() for text in inputs for p in _expand(str(text))))
  for path in paths:
    if path.suffix.lower() not in io.SUPPORTED_SUFFIXES:
      raise InputError(f"{path}: not a point cloud format spinnet_jax reads "
                       f"({', '.join(io.SUPPORTED_SUFFIXES)}); list files end in "
                       f"{'/'.join(LIST_SUFFIXES)}.")
  return [CloudInput(name, str(path), lambda path=path: io.read_point_cloud(path))
          for name, path in zip(_unique_names(paths), paths)]


def dataset_inputs(dataset) -> list[CloudInput]:
  """CloudInputs of every fragment a `RegistrationDataset`'s pairs use (`scene-fragment`)."""
  return [CloudInput(f"{scene}-{fragment}".replace(os.sep, "_"),
                     f"{dataset.name}:{scene}/{fragment}",
                     lambda key=(scene, fragment): dataset.load_points(key))
          for scene, fragment in dataset.fragments]


# Fields files of earlier releases lack, and what they mean there (nothing converted the cloud).
_EARLIER_DEFAULTS = {"scale": "1.0", "units": "m"}


def _field(stored: dict, name: str):
  return stored.get(name, _EARLIER_DEFAULTS.get(name))


def recorded_scale(path) -> Optional[float]:
  """The factor a descriptor file's cloud was multiplied by (1.0 for files that predate the
  field), or None when the file cannot be read (its verification says why)."""
  try:
    with np.load(path, allow_pickle=False) as data:
      return float(str(data["scale"])) if "scale" in data.files else 1.0
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
    return None


def verify(path: pathlib.Path, expected: dict) -> Optional[str]:
  """None when `path` is a whole, matching output; else why it must be described again."""
  try:
    stored = descriptor_files.check(path, required=_FIELDS)
  except descriptor_files.DescriptorFileError as e:
    return str(e)
  for name, value in expected.items():
    if str(_field(stored, name)) != str(value):
      return f"{name} is {_field(stored, name)!s}, this run's is {value!s}"
  if stored["descriptors"].shape[1] != 32:
    return f"descriptors of dimension {stored['descriptors'].shape[1]}, not 32"
  return None


def _spec_of(spec: str, cloud: CloudInput) -> keypoints_lib.KeypointSpec:
  if "{stem}" in spec or "{name}" in spec:
    spec = spec.format(stem=pathlib.Path(cloud.source).stem, name=cloud.name)
  return keypoints_lib.parse_spec(spec)


def _grows(stored_spec: str, spec: keypoints_lib.KeypointSpec) -> bool:
  """Whether a file described with `stored_spec` holds a prefix of `spec`'s keypoints (the same
  sampling order, another count)."""
  try:
    stored = keypoints_lib.parse_spec(stored_spec)
  except ValueError:
    return False
  return spec.method != "file" and stored.method != "file" and stored.order == spec.order


def describe_files(inputs: Sequence[CloudInput | str | os.PathLike], output_dir, *,
                   keypoints: str = "random:1000", model="3dmatch", seed: int = 0,
                   precision: str = "float32", batch_size: Optional[int] = None,
                   shard: Optional[tuple[int, int]] = None, scale: float = 1.0,
                   units: str = "m") -> DescribeFilesResult:
  """Describes every cloud of `inputs` into `output_dir/<name>.npz` (see the module docstring).

  Args:
    inputs: `CloudInput`s, or file paths, globs and list files (as `file_inputs` reads them).
    output_dir: the folder of results (created); shared by every process of a job.
    keypoints: `random:N`, `voxel:SIZE:N`, `fps:N` (default random:1000, as `register`), or a
      keypoint file, or a template of one with `{stem}` (the cloud file's stem) or `{name}` (its
      output name). Sampled keypoints are nested: a file described at a smaller count of the
      same method grows by the new keypoints only, and one described at a larger count is kept
      (it holds these as its first rows).
    model: what `spinnet_jax.load_pretrained` takes (a preset name, a .pkl, a run directory).
    seed: keypoint draws and patch sampling, with each cloud's own points
      (`spinnet_jax.keypoints.cloud_seed`, as `register` draws), whichever process.
    precision: "float32" (parity) or "bfloat16".
    batch_size: patches per network call (default: the device's, see `spinnet_jax.describe`).
    shard: (index, count): describe only every count-th cloud from index, for independent jobs
      that never talk to each other (a SLURM job array); default: this process's share of a
      `jax.distributed` job (all clouds in a plain run).
    scale: multiplies every cloud (and the coordinates of keypoint files, which are in the
      clouds' units; indices need nothing) first: metres per file unit, as
      `spinnet-describe --units/--scale` gives it. Recorded in each file, with `units`.
    units: the files' unit that `scale` converts, as recorded ("ft", "file units"; "m").

  Returns:
    This process's `DescribeFilesResult`.
  """
  from spinnet_jax import api  # pylint: disable=g-import-not-at-top
  from spinnet_jax.version import __version__  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor.network import check_precision  # pylint: disable=g-import-not-at-top
  check_precision(precision)
  if "{" not in keypoints:
    keypoints_lib.parse_spec(keypoints)  # a bad spec fails before any cloud is read
  clouds = [c for c in inputs if isinstance(c, CloudInput)]
  paths = [c for c in inputs if not isinstance(c, CloudInput)]
  clouds = sorted(clouds + (file_inputs(paths) if paths else []), key=lambda c: c.name)
  names = [c.name for c in clouds]
  repeated = sorted({n for n in names if names.count(n) > 1})
  if repeated:
    raise InputError(f"two inputs would write the same file: {', '.join(repeated[:4])}.")
  loaded = model_lib.load_pretrained(model)
  output_dir = pathlib.Path(output_dir)
  output_dir.mkdir(parents=True, exist_ok=True)
  if shard is None:
    share = distributed.process_share(clouds)
  else:
    index, count = shard
    if count < 1 or not 0 <= index < count:
      raise InputError(f"shard {index}/{count}: the index must be in 0..count-1.")
    share = clouds[index::count]
  start = time.perf_counter()
  result = DescribeFilesResult([], [], len(share), len(clouds), 0.0)
  bar = progress_bar(len(share), f"describing (process {_process_label()})", "cloud")
  try:
    for cloud in share:
      path = output_dir / f"{cloud.name}.npz"
      # The package version is part of what must match: descriptors of another release may
      # come from other code, so they are described again.
      expected = dict(source=cloud.source, model=loaded.source, preset=loaded.preset.name,
                      keypoint_spec=keypoints, seed=seed, precision=precision,
                      scale=repr(float(scale)), units=units, spinnet_jax_version=__version__)
      spec = _spec_of(keypoints, cloud)
      why = verify(path, expected) if path.exists() else "not described yet"
      held = _held_prefix(path, expected, spec) if why is not None and path.exists() else None
      if why is None or (held is not None and len(held["keypoints"]) >= spec.count):
        result.skipped.append(path)  # (a file of the same order and more keypoints holds these)
      else:
        if path.exists() and held is None:
          logger.warning("%s: %s; describing it again.", path, why)
        tick = time.perf_counter()
        raw = cloud.load()
        points = raw * scale if scale != 1 else raw
        # The cloud's own seed, as register's: describing here then registering from the file
        # gives what registering directly gives.
        cloud_seed = keypoints_lib.cloud_seed(seed, points)
        if spec.method == "file":  # coordinates in the cloud's units, converted as the cloud is
          kp = np.asarray(spec.sample(raw), np.float64) * scale
        else:
          kp = np.asarray(spec.sample(points, seed=cloud_seed), np.float64)
        start_row = 0
        if held is not None:
          start_row = len(held["keypoints"])
          if not np.array_equal(held["keypoints"], kp[:start_row]):
            logger.warning("%s: its keypoints are not the first %d of %s for this cloud; "
                           "describing it again.", path, start_row, spec)
            start_row = 0
        if start_row >= len(kp):  # a cloud with fewer points than the count: nothing new
          desc = held["descriptors"][:len(kp)]
        else:
          desc = np.asarray(api.describe(points, kp[start_row:], model=loaded, seed=cloud_seed,
                                         precision=precision, batch_size=batch_size))
          if start_row:
            desc = np.concatenate([held["descriptors"], desc], axis=0)
        descriptor_files.write(path, kp, desc, **expected)
        result.written.append(path)
        result.described += max(len(kp) - start_row, 0)
        logger.info("%s: %d points, %d keypoints (%d described now) in %.1f s -> %s",
                    cloud.source, len(points), len(kp), max(len(kp) - start_row, 0),
                    time.perf_counter() - tick, path)
      bar.update(1)
  finally:
    bar.close()
  result.seconds = time.perf_counter() - start
  return result


def _held_prefix(path: pathlib.Path, expected: dict, spec) -> Optional[dict]:
  """A file that verifies in everything but its keypoint count, of `spec`'s sampling order:
  its keypoints are a prefix of this run's (or this run's of its), so only the difference needs
  describing. None otherwise."""
  try:
    stored = descriptor_files.check(path, required=_FIELDS)
  except descriptor_files.DescriptorFileError:
    return None
  same = all(str(_field(stored, k)) == str(v) for k, v in expected.items()
             if k != "keypoint_spec")
  return stored if same and _grows(str(stored["keypoint_spec"]), spec) else None


def _process_label() -> str:
  import jax  # pylint: disable=g-import-not-at-top
  return f"{jax.process_index() + 1}/{jax.process_count()}"


def read_descriptors(path) -> dict:
  """One output file as a dict (arrays, and metadata as str or int); raises if it
  does not verify."""
  try:
    return descriptor_files.check(path)
  except descriptor_files.DescriptorFileError as e:
    raise InputError(f"{path}: {e} (a damaged file; delete it and rerun spinnet-describe).") from e
