"""The evaluation's on-disk descriptor cache: one verified .npz per cloud, extended, safe to share.

An entry is keyed by everything that decides its descriptors: the backend's identity (weights,
preset, network precision), a fingerprint of the code that computes them (`code_fingerprint`:
what the code does, not where it lives), the jax and jaxlib versions, the backend (cpu, gpu, tpu)
and device kind that ran them (XLA's arithmetic can change with either; FPFH adds the open3d
version), the points, the seed and the keypoints' *order*: the sequence of which the keypoints
asked for are a prefix (`spinnet_jax.keypoints`: `random:250` is the first 250 of `random:1000`).
An entry holds the first M keypoints of its order and their descriptors. Asked for K of them, the
cache returns the first K when K <= M, and otherwise describes only the K - M it lacks and extends
the entry; a call without an order keys the entry by the keypoints themselves (exact reuse only).
Each entry is a descriptor file (`spinnet_jax.storage.descriptor_files`: the keypoints, the
descriptors and the SHA-256 over both); a read checks them, that every value is finite and that
the stored keypoints are the ones asked for, and anything else (a damaged zip, a zero-byte file,
NaN or overwritten values, another shape, other keypoints) is recomputed with a warning rather
than fed to the metrics. Writes go to a uniquely named temporary file and are renamed into place,
so several evaluations can share one cache folder.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.metadata
import logging
import pathlib
from typing import Optional

import numpy as np

from spinnet_jax.storage import descriptor_files


logger = logging.getLogger(__name__)

_FORMAT = "spinnet_jax.descriptor_cache/4"  # 4: entries per keypoint order, extended as needed
_PACKAGE = pathlib.Path(__file__).resolve().parent.parent  # spinnet_jax/, this file is in storage/
# The modules whose code decides a backend's descriptors; any other backend name fingerprints
# the whole package (safe, if it invalidates more often). tests/storage/test_descriptor_cache.py
# checks that every package module these import is here or in _DECIDES_NOTHING.
_CODE_FOR_BACKEND = {
    # compilation.py: the XLA options of each precision change how the arithmetic is rounded.
    "spinnet": ("api.py", "descriptor/ball_query.py", "descriptor/batching.py",
                "descriptor/compilation.py", "descriptor/model.py", "descriptor/network.py",
                "descriptor/padding.py", "descriptor/patches.py", "descriptor/presets.py",
                "descriptor/programs.py", "descriptor/spatial_transformer.py",
                "descriptor/torch_layout.py", "descriptor/voxel_query.py",
                "weights/torch_checkpoint.py"),
    "fpfh": ("registration/alignment.py",),
}
# Package modules the describing code imports that cannot change a descriptor, with why.
_DECIDES_NOTHING = {
    "errors.py": "exception types",
    "progress.py": "progress bars",
    "descriptor/input_checks.py": "checks that raise on bad input, before describing",
    "descriptor/device_memory.py": "how many patches one call holds; rows are computed alone",
    "descriptor/checkpoints.py": "reads training runs; their weights are in the identity",
    "weights/released.py": "downloads and checksums; the weights are in the identity",
}

# Code that computes, bit for bit, what the code of an earlier fingerprint computed: its
# fingerprint maps to the earlier one, so the cache keeps reading the entries that code wrote. An
# entry is added only with the reason its results cannot differ and what was compared;
# tests/storage/test_descriptor_cache.py pins the spinnet fingerprint, so any other change to the
# code above either changes the key on purpose (the pin is updated) or comes here with its evidence.
_SAME_RESULTS_AS = {
    # 2026-12-25, the eager describe's scan order from one program per cloud bucket
    # (`batching.scan_order`, `patches.padded_scan_order`: the same integers as
    # `jax.random.permutation`, checked at bucket and round edges by tests/package/test_api.py)
    # and its gather and padding in numpy (copies of the same float32 values). Compared: the
    # released 3DMatch model on redkitchen cloud_bin_0, 64 keypoints, descriptors bit-identical.
    "a5287011439ffc55": "da3c82285c17febf",
}


class _Normalised(ast.NodeTransformer):
  """Drops what cannot change a result: docstrings, imports and type annotations."""

  def generic_visit(self, node):
    node = super().generic_visit(node)
    for field in ("body", "orelse", "finalbody"):
      body = getattr(node, field, None)
      if not isinstance(body, list):
        continue
      kept = [s for s in body if not isinstance(s, (ast.Import, ast.ImportFrom)) and not (
          isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant) and
          isinstance(s.value.value, str))]
      if body and not kept and not isinstance(node, ast.Module):
        kept = [ast.Pass()]
      setattr(node, field, kept)
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
      node.returns = None
    if isinstance(node, ast.arg):
      node.annotation = None
    if isinstance(node, ast.AnnAssign):
      node.annotation = ast.Constant(None)
    return node


def _definitions(source: str) -> list[str]:
  """A module's top-level statements as normalised AST dumps (no comments, docstrings, imports,
  annotations, layout or line numbers)."""
  tree = _Normalised().visit(ast.parse(source))
  return [ast.dump(s, annotate_fields=False, include_attributes=False) for s in tree.body]


@functools.lru_cache(maxsize=None)
def code_fingerprint(backend_name: str) -> str:
  """A hash of what the code that computes `backend_name`'s descriptors does.

  The multiset of the modules' top-level definitions, each normalised (`_definitions`), so that
  moving a definition between these modules, renaming or splitting a file, rewrapping lines or
  editing comments and docstrings keep the cache's entries, while any change to a statement,
  a constant or a default invalidates them, unless `_SAME_RESULTS_AS` records that the changed
  code computes the same descriptors bit for bit.
  """
  names = _CODE_FOR_BACKEND.get(backend_name)
  sources = ([_PACKAGE / n for n in names] if names is not None
             else sorted(_PACKAGE.rglob("*.py")))
  items = []
  for path in sources:
    items += _definitions(path.read_text()) if path.exists() else [f"(missing {path.name})"]
  digest = hashlib.sha256()
  for item in sorted(items):
    digest.update(item.encode() + b"\0")
  fingerprint = digest.hexdigest()[:16]
  return _SAME_RESULTS_AS.get(fingerprint, fingerprint)


def package_version() -> str:
  try:
    return importlib.metadata.version("spinnet-jax")
  except importlib.metadata.PackageNotFoundError:  # run from a source tree, not installed
    return "0+unknown"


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


def _exact_order(keypoints) -> str:
  """The order of keypoints that belong to no named sequence: the keypoints themselves."""
  return "exact:" + hashlib.sha1(np.ascontiguousarray(keypoints, np.float64).tobytes()).hexdigest()


class DescriptorCache:
  """One .npz per cloud and keypoint order under `root` (see the module docstring).

  `hits` counts calls answered from an entry alone, `extended` calls that described only the
  keypoints an entry lacked, `recomputed` damaged entries replaced, and `described` the patches
  described (the keypoints passed to the backend), so a caller can say what a run cost.
  """

  def __init__(self, root: Optional[pathlib.Path], *, memory: bool = False):
    """`root`: the folder of entries; None with `memory` keeps them in this object (one
    process's registrations: a cloud described at 250 keypoints grows to 1,000 without
    describing the 250 again); None without it describes every call anew."""
    self.root = None if root is None else pathlib.Path(root)
    self._memory = {} if self.root is None and memory else None
    self.hits = 0
    self.extended = 0
    self.recomputed = 0
    self.described = 0

  def key(self, backend, points, keypoints, seed: int, *, order: Optional[str] = None) -> str:
    # The precision is in the identity already; named again so that a backend built by hand
    # with the same identity and another precision still gets entries of its own.
    h = hashlib.sha1(backend.identity.encode())
    h.update(f"|precision={getattr(backend, 'precision', None)}".encode())
    h.update(f"|{_FORMAT}|{code_fingerprint(backend.name)}|".encode())
    h.update(f"{runtime_identity(backend.name)}|".encode())
    h.update(np.ascontiguousarray(points, dtype=np.float64).tobytes())
    h.update(f"|seed={seed}|order={order or _exact_order(keypoints)}".encode())
    return h.hexdigest()

  def path(self, backend, points, keypoints, seed: int, *,
           order: Optional[str] = None) -> pathlib.Path:
    key = self.key(backend, points, keypoints, seed, order=order)
    return self.root / backend.name / f"{key}.npz"

  def _read(self, path: pathlib.Path, num_keypoints: Optional[int] = None) -> dict:
    """The verified keypoints and descriptors of an entry; ValueError saying what is wrong."""
    return descriptor_files.check(path, num_keypoints=num_keypoints)

  def _write(self, path: pathlib.Path, descriptors: np.ndarray, keypoints) -> None:
    # Atomic: readers see the old entry or the whole new one.
    descriptor_files.write(path, np.asarray(keypoints, np.float32), descriptors)

  def _describe(self, backend, points, keypoints, seed) -> np.ndarray:
    self.described += len(keypoints)
    return np.asarray(backend.describe(points, keypoints, seed), dtype=np.float32)

  def get_or_compute(self, backend, points, keypoints, seed, *,
                     order: Optional[str] = None) -> np.ndarray:
    """The (K, D) descriptors of `keypoints`, from the cache where it holds them.

    Args:
      backend: a `DescriptorBackend`.
      points: (N, 3) cloud.
      keypoints: (K, 3) keypoints.
      seed: the patch seed.
      order: names the sequence the keypoints are a prefix of (e.g. `KeypointSpec.order`,
        "random"); the entry then serves and grows with every count of it. None: the keypoints
        are their own order (reused only when asked for exactly).
    """
    keypoints = np.asarray(keypoints)
    if self.root is None and self._memory is None:
      return self._describe(backend, points, keypoints, seed)
    if self._memory is not None:
      path = self.key(backend, points, keypoints, seed, order=order)
      exists = path in self._memory
    else:
      path = self.path(backend, points, keypoints, seed, order=order)
      exists = path.exists()
    stored = None
    if exists:
      try:
        stored = self._memory[path] if self._memory is not None else self._read(path)
        held = len(stored["keypoints"])
        common = min(held, len(keypoints))
        if not np.array_equal(stored["keypoints"][:common],
                              keypoints[:common].astype(np.float32)):
          raise ValueError(f"its first {common} keypoints are not the ones asked for")
      except ValueError as e:
        stored = None
        self.recomputed += 1
        logger.warning("Cached descriptors %s are damaged (%s); recomputing them and replacing "
                       "the entry.", path, e)
    if stored is not None and held >= len(keypoints):
      self.hits += 1
      return stored["descriptors"][:len(keypoints)]
    if stored is not None:
      self.extended += 1
      new = self._describe(backend, points, keypoints[held:], seed)
      descriptors = np.concatenate([stored["descriptors"], new], axis=0)
    else:
      descriptors = self._describe(backend, points, keypoints, seed)
    if self._memory is not None:
      self._memory[path] = {"keypoints": np.asarray(keypoints, np.float32),
                            "descriptors": descriptors}
    else:
      self._write(path, descriptors, keypoints)
    return descriptors
