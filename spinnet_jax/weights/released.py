"""The released SpinNet checkpoints: where they live in the local cache and how to fetch them.

`fetch_official_weights` downloads a release file once into `cache_dir()` (`$SPINNET_JAX_HOME`),
checks its SHA-256 before it is used, and tells the user how to place the file by hand when there
is no network or the cache folder cannot be written. Downloads go to a uniquely named temporary file
beside the target (`spinnet_jax.files.atomic_write`) and are renamed into place only once
verified, so concurrent processes sharing a cache never see a partial file; temporary files left
by a killed download are removed later. The files are PyTorch checkpoints, read without torch by
`spinnet_jax.weights.torch_checkpoint`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import http.client
import logging
import os
import pathlib
import time
import urllib.error
import urllib.request

import numpy as np

# Also importable from here (public names), where they lived before the reader got its module.
from spinnet_jax import files
from spinnet_jax.errors import InputError
from spinnet_jax.weights.torch_checkpoint import read_torch_state_dict

logger = logging.getLogger(__name__)

DEFAULT_WEIGHTS_URL = ("https://raw.githubusercontent.com/QingyongHu/SpinNet/"
                       "5581e7d184bc3b4d525d5b5e58777ea04dfdc9ab/pre-trained_models")
WEIGHTS_URL_ENV = "SPINNET_JAX_WEIGHTS_URL"
HOME_ENV = "SPINNET_JAX_HOME"

_CHUNK_BYTES = 1 << 20
# Generous for a 2 MB file on a slow link, short enough that an unreachable host fails promptly.
_TIMEOUT_S = 60.0
# A .part file this old belongs to no running download (one takes seconds): it is left over.
_STALE_PART_S = 3600.0
# Shared caches: every user may read the weights, whatever the downloader's umask.
_FILE_MODE = 0o644


class WeightsUnavailableError(RuntimeError):
  """The official weights are neither cached nor obtainable (offline, HTTP error, bad hash)."""


@dataclasses.dataclass(frozen=True)
class OfficialWeights:
  """One released checkpoint of the SpinNet authors.

  Attributes:
    name: the data set it was trained on ("3DMatch" or "KITTI").
    filename: the file name in the release and in the cache.
    sha256: hex SHA-256 of the released file.
  """

  name: str
  filename: str
  sha256: str

  @property
  def default_url(self) -> str:
    """The official download URL (pinned to the release commit)."""
    return f"{DEFAULT_WEIGHTS_URL}/{self.filename}"

  @property
  def url(self) -> str:
    """Where the file is downloaded from: `$SPINNET_JAX_WEIGHTS_URL/<filename>` if set."""
    base = os.environ.get(WEIGHTS_URL_ENV) or DEFAULT_WEIGHTS_URL
    return f"{base.rstrip('/')}/{self.filename}"


OFFICIAL_WEIGHTS: dict[str, OfficialWeights] = {
    "3DMatch": OfficialWeights(
        "3DMatch", "3DMatch_best.pkl",
        "137fed217a5303c192976bcb2808aa6b38563d6026f017e58d8e6c64427ef9f2"),
    "KITTI": OfficialWeights(
        "KITTI", "KITTI_best.pkl",
        "9301fec4a8cf2ef45355f6970f2e6b430d7d00cf06f47fcf7d81e4ec0706a520"),
}

# ----------------------------------------------------------------------------------------------
# The local cache of released files.


def cache_dir() -> pathlib.Path:
  """The folder holding downloaded weights: `$SPINNET_JAX_HOME`, else `~/.cache/spinnet_jax`."""
  return pathlib.Path(os.environ.get(HOME_ENV) or "~/.cache/spinnet_jax").expanduser()


# The hex SHA-256 of a file, read in chunks (the name model.py and the tests use).
sha256_file = files.sha256_of


def _lookup(name: str) -> OfficialWeights:
  for entry in OFFICIAL_WEIGHTS.values():
    if name.lower() in (entry.name.lower(), entry.filename.lower()):
      return entry
  known = ", ".join(f"{e.name!r} ({e.filename})" for e in OFFICIAL_WEIGHTS.values())
  raise InputError(f"Unknown official SpinNet weights {name!r}; choose one of {known}.")


def _unavailable(entry: OfficialWeights, target: pathlib.Path, problem: str) -> str:
  return (f"{problem}. To fix: download {entry.default_url} by hand (SHA-256 {entry.sha256}) "
          f"and put it at {target}, or set {HOME_ENV} to a folder that holds {entry.filename}.")


def _unwritable(entry: OfficialWeights, target: pathlib.Path, error: OSError) -> str:
  return (f"Cannot write the SpinNet {entry.name} weights into the cache folder {target.parent} "
          f"({type(error).__name__}: {error.strerror or error}). To fix: set {HOME_ENV} to a "
          f"folder you can write (export {HOME_ENV}=$HOME/.cache/spinnet_jax), or ask the owner "
          f"of {target.parent} to put {entry.filename} there (download {entry.default_url}, "
          f"SHA-256 {entry.sha256}).")


def _remove_stale_parts(entry: OfficialWeights, folder: pathlib.Path) -> None:
  """Deletes temporary files of `entry` that no running download can still own (killed ones).

  `files.atomic_write` names them `.<file>.<random>.tmp`; versions before it,
  `.<file>.<random>.part`.
  """
  now = time.time()
  leftovers = [*folder.glob(f".{entry.filename}.*.tmp"), *folder.glob(f".{entry.filename}.*.part")]
  for part in leftovers:
    try:
      if now - part.stat().st_mtime > _STALE_PART_S:
        part.unlink()
        logger.info("Removed %s, left over from an interrupted download.", part)
    except OSError:  # gone already (another process cleaned it) or not ours to delete
      pass


def _download(entry: OfficialWeights, target: pathlib.Path) -> None:
  """Streams `entry.url` into `target`, verifying its SHA-256; leaves nothing behind on failure."""
  url = entry.url
  # `files.atomic_write`: a reader sees either no file or the whole verified file, never a partial
  # download, and two processes downloading at once do not write into each other's file.
  try:
    with files.atomic_write(target, durable=True) as out:
      logger.info("Downloading the official SpinNet %s weights from %s to %s", entry.name, url,
                  target)
      digest = hashlib.sha256()
      try:
        with urllib.request.urlopen(url, timeout=_TIMEOUT_S) as response:
          for chunk in iter(lambda: response.read(_CHUNK_BYTES), b""):
            digest.update(chunk)
            out.write(chunk)
      except (urllib.error.URLError, http.client.HTTPException, OSError) as e:
        # HTTPError's str names the status code; URLError's reason is the socket error.
        reason = e if isinstance(e, urllib.error.HTTPError) else getattr(e, "reason", None) or e
        raise WeightsUnavailableError(
            _unavailable(entry, target, f"Could not download {url} ({reason})")) from e
      if digest.hexdigest() != entry.sha256:
        raise WeightsUnavailableError(_unavailable(
            entry, target, f"The file downloaded from {url} has SHA-256 {digest.hexdigest()}, "
            f"expected {entry.sha256} (a corrupted or wrong file; it was discarded)"))
      os.fchmod(out.fileno(), _FILE_MODE)
  except WeightsUnavailableError:
    raise
  except OSError as e:  # the folder or the temporary file could not be created
    raise WeightsUnavailableError(_unwritable(entry, target, e)) from e
  logger.info("Saved %s (SHA-256 verified)", target)


def fetch_official_weights(name: str, *, download: bool = True) -> pathlib.Path:
  """The path of a released checkpoint in the cache, downloading it first if needed.

  Args:
    name: "3DMatch" or "KITTI" (any case), or the release file name such as "KITTI_best.pkl".
    download: whether a missing or corrupted cached file may be (re-)downloaded.

  Returns:
    The path of the cached file, whose SHA-256 matches the release.

  Raises:
    ValueError: `name` is not a released checkpoint.
    WeightsUnavailableError: the file is not cached (or its hash is wrong, or it cannot be read)
      and could not be downloaded (offline, the cache folder is not writable) or `download` is
      False; the message says where to put the file by hand.
  """
  entry = _lookup(name)
  target = cache_dir() / entry.filename
  if target.parent.is_dir():
    _remove_stale_parts(entry, target.parent)
  if target.is_file():
    try:
      found = sha256_file(target)
    except OSError as e:
      raise WeightsUnavailableError(_unavailable(
          entry, target, f"The cached {target} cannot be read ({e.strerror or e})")) from e
    if found == entry.sha256:
      logger.debug("Using cached %s", target)
      return target
    problem = (f"The cached {target} has SHA-256 {found}, expected {entry.sha256} (corrupted or "
               "not the released file)")
    if not download:
      raise WeightsUnavailableError(_unavailable(entry, target, problem + " and download=False"))
    logger.warning("%s; downloading it again.", problem)
  elif not download:
    raise WeightsUnavailableError(
        _unavailable(entry, target, f"{target} does not exist and download=False"))
  _download(entry, target)
  return target


def official_weights_for_sha256(digest: str) -> OfficialWeights | None:
  """The released checkpoint whose file has this SHA-256, or None for any other file."""
  for entry in OFFICIAL_WEIGHTS.values():
    if entry.sha256 == digest:
      return entry
  return None


def load_official_state_dict(name: str, *, download: bool = True) -> dict[str, np.ndarray]:
  """The tensors of a released checkpoint: `read_torch_state_dict(fetch_official_weights(...))`."""
  return read_torch_state_dict(fetch_official_weights(name, download=download))
