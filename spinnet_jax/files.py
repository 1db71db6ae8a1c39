"""The one way the package writes a file: beside it under a unique name, then renamed into place.

Every file spinnet_jax writes (descriptor files and cache entries, checksum records, the overlap
and ground-truth caches, downloaded weights, trimmed metrics) goes through `atomic_write`: the
bytes go to a new temporary file in the target's folder (created exclusively under a random name,
so processes writing the same target never share one), and only a complete file is renamed onto
the target, so a reader sees the old file or the whole new one, never a part; on any error the
temporary file is removed and the target is untouched. New files get the mode the umask gives
(0644 under the usual umask, as any file the user writes; not mkstemp's 0600).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import secrets
from typing import Any, Iterator, IO

import numpy as np

_CHUNK = 1 << 20


def sha256_of(path: os.PathLike | str) -> str:
  """The SHA-256 (hex) of a file's bytes."""
  digest = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(_CHUNK), b""):
      digest.update(chunk)
  return digest.hexdigest()


def _open_new(path: pathlib.Path) -> tuple[int, pathlib.Path]:
  for _ in range(100):
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
      return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
    except FileExistsError:
      continue
  raise FileExistsError(f"{path.parent}: could not create a temporary file for {path.name}.")


@contextlib.contextmanager
def atomic_write(path: os.PathLike | str, *, text: bool = False,
                 durable: bool = False) -> Iterator[IO]:
  """Yields a new file that replaces `path` when the block ends without an error.

  Args:
    path: the target (its folder is created).
    text: a text file (UTF-8) instead of a binary one.
    durable: fsync the file before the rename (a download worth keeping across a power cut).
  """
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = _open_new(path)
  try:
    with os.fdopen(fd, "w" if text else "wb", **({"encoding": "utf-8"} if text else {})) as f:
      yield f
      if durable:
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise


def write_text(path: os.PathLike | str, text: str) -> None:
  with atomic_write(path, text=True) as f:
    f.write(text)


def write_json(path: os.PathLike | str, payload: Any, **dump_options) -> None:
  """`payload` as JSON (`dump_options` go to `json.dump`, e.g. indent=1)."""
  with atomic_write(path, text=True) as f:
    json.dump(payload, f, **dump_options)


def write_npz(path: os.PathLike | str, **arrays) -> None:
  """An uncompressed .npz of `arrays` (np.savez)."""
  with atomic_write(path) as f:
    np.savez(f, **arrays)


def write_npy(path: os.PathLike | str, array: np.ndarray) -> None:
  with atomic_write(path) as f:
    np.save(f, array)
