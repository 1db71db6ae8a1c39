"""The evaluation's on-disk descriptor cache: one verified .npz per fragment, safe to share.

An entry is keyed by everything that decides its descriptors: the backend's identity (weights,
preset, network precision), the package version, a fingerprint of the source of the modules that
compute them, the jax and jaxlib versions, the backend (cpu, gpu, tpu) and device kind that ran
them (XLA's arithmetic can change with either; FPFH adds the open3d version), the points, the
keypoints and the seed, so neither a fix to the code nor an upgrade or a move to another device
reuses stale descriptors.
Each entry is a descriptor file (`spinnet_jax.storage.descriptor_files`: the keypoints, the
descriptors and the SHA-256 over both); a read checks them and that every value is
finite, and anything else (a damaged zip, a zero-byte file, NaN or overwritten values, another
shape) is recomputed with a warning rather than fed to the metrics. Writes go to a uniquely named
temporary file and are renamed into place, so several evaluations can share one cache folder.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import logging
import pathlib
from typing import Optional

import numpy as np

from spinnet_jax.storage import descriptor_files


logger = logging.getLogger(__name__)

_FORMAT = "spinnet_jax.descriptor_cache/3"  # 3: entries in descriptor_files' format
_PACKAGE = pathlib.Path(__file__).resolve().parent.parent  # spinnet_jax/, this file is in storage/
# The modules whose code decides a backend's descriptors; any other backend name fingerprints
# the whole package (safe, if it invalidates more often).
_CODE_FOR_BACKEND = {
    # compilation.py: the XLA options of each precision change how the arithmetic is rounded.
    "spinnet": ("api.py", "descriptor/ball_query.py", "descriptor/batching.py",
                "descriptor/compilation.py", "descriptor/model.py", "descriptor/network.py",
                "descriptor/patches.py", "descriptor/presets.py", "descriptor/programs.py",
                "descriptor/spatial_transformer.py", "descriptor/torch_layout.py",
                "descriptor/voxel_query.py", "weights/torch_checkpoint.py"),
    "fpfh": ("registration/alignment.py",),
}


def package_version() -> str:
  try:
    return importlib.metadata.version("spinnet-jax")
  except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
    return "0+unknown"


@functools.lru_cache(maxsize=None)
def code_fingerprint(backend_name: str) -> str:
  """A hash of the source files that compute `backend_name`'s descriptors."""
  names = _CODE_FOR_BACKEND.get(backend_name)
  sources = ([_PACKAGE / n for n in names] if names is not None
             else sorted(_PACKAGE.rglob("*.py")))
  digest = hashlib.sha256()
  for path in sources:
    digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0")
    digest.update(path.read_bytes() if path.exists() else b"(missing)")
  return digest.hexdigest()[:16]


def _version(name: str) -> str:
  try:
    return importlib.metadata.version(name)
  except importlib.metadata.PackageNotFoundError:
    return "none"


def runtime_identity(backend_name: str) -> str:
  """What ran the descriptors: jax, jaxlib, the default backend and its device kind.

  Read at each call (not cached), so a process that changes devices gets other keys.
  """
  import jax  # pylint: disable=g-import-not-at-top  (a cache of FPFH alone needs no jax import)
  import jaxlib  # pylint: disable=g-import-not-at-top
  devices = jax.devices()
  kind = devices[0].device_kind if devices else "none"
  parts = [f"jax={jax.__version__}", f"jaxlib={jaxlib.__version__}",
           f"backend={jax.default_backend()}", f"device={kind}"]
  if backend_name == "fpfh":
    parts.append(f"open3d={_version('open3d')}")
  return "|".join(parts)


class DescriptorCache:
  """One .npz per fragment under `root`, keyed by descriptor, code, runtime, points, keypoints
  and seed."""

  def __init__(self, root: Optional[pathlib.Path]):
    self.root = None if root is None else pathlib.Path(root)
    self.hits = 0
    self.recomputed = 0

  def key(self, backend, points, keypoints, seed: int) -> str:
    # The precision is in the identity already; named again so that a backend built by hand
    # with the same identity and another precision still gets entries of its own.
    h = hashlib.sha1(backend.identity.encode())
    h.update(f"|precision={getattr(backend, 'precision', None)}".encode())
    h.update(f"|{_FORMAT}|{package_version()}|{code_fingerprint(backend.name)}|".encode())
    h.update(f"{runtime_identity(backend.name)}|".encode())
    for array in (points, keypoints):
      h.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    h.update(str(seed).encode())
    return h.hexdigest()

  def _read(self, path: pathlib.Path, num_keypoints: int) -> np.ndarray:
    """The verified descriptors of an entry; ValueError saying what is wrong otherwise."""
    return descriptor_files.check(path, num_keypoints=num_keypoints)["descriptors"]

  def _write(self, path: pathlib.Path, descriptors: np.ndarray, keypoints) -> None:
    # Atomic: readers see the old entry or the whole new one.
    descriptor_files.write(path, np.asarray(keypoints, np.float32), descriptors)

  def get_or_compute(self, backend, points, keypoints, seed) -> np.ndarray:
    if self.root is None:
      return backend.describe(points, keypoints, seed)
    path = self.root / backend.name / f"{self.key(backend, points, keypoints, seed)}.npz"
    if path.exists():
      try:
        descriptors = self._read(path, len(keypoints))
        self.hits += 1
        return descriptors
      except ValueError as e:
        self.recomputed += 1
        logger.warning("Cached descriptors %s are damaged (%s); recomputing them and replacing "
                       "the entry.", path, e)
    descriptors = np.asarray(backend.describe(points, keypoints, seed), dtype=np.float32)
    self._write(path, descriptors, keypoints)
    return descriptors
