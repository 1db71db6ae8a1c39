"""Checksums of checkpoint folders: recorded when a checkpoint is saved, verified before a load.

`record_checksums` writes `checksums.json` into a folder: the size and SHA-256 of every file under
it. `verify_checksums` compares the files with it before anything reads them, because Orbax loads
a flipped byte in an array file as plausible, different weights (and a flip in the optimiser
state as a silently different trajectory). Errors name the checkpoint, the file and the fix.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
from typing import Iterable

from spinnet_jax import files
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

CHECKSUMS_FILE = "checksums.json"
_FORMAT = "spinnet_jax.checksums/1"
# The name of a training workdir's checkpoint folder (checkpoints.CHECKPOINT_SUBDIR).
_STEPS_FOLDER = "checkpoints"

PathLike = str | os.PathLike


class CheckpointIntegrityError(InputError):
  """A checkpoint's files differ from the checksums recorded when it was saved, or are missing."""


def _checkpoint_files(directory: pathlib.Path) -> list[pathlib.Path]:
  return sorted(p for p in directory.rglob("*") if p.is_file() and p.name != CHECKSUMS_FILE
                and not p.name.startswith(f".{CHECKSUMS_FILE}."))


def record_checksums(directory: PathLike) -> pathlib.Path:
  """Writes `<directory>/checksums.json`: the size and SHA-256 of every file under `directory`.

  Written through a uniquely named temporary file and an atomic rename, so a reader sees either
  no record or a whole one.
  """
  directory = pathlib.Path(directory)
  sizes = {p.relative_to(directory).as_posix(): {"bytes": p.stat().st_size,
                                                 "sha256": files.sha256_of(p)}
           for p in _checkpoint_files(directory)}
  record = {"format": _FORMAT, "files": sizes}
  files.write_json(directory / CHECKSUMS_FILE, record, indent=1, sort_keys=True)
  return directory / CHECKSUMS_FILE


def describe_checkpoint(directory: pathlib.Path) -> str:
  """'step N of the training run in W' for a step folder, else 'the model directory D'."""
  if directory.name.isdigit() and directory.parent.name == _STEPS_FOLDER:
    return f"step {directory.name} of the training run in {directory.parent.parent}"
  return f"the model directory {directory}"


def verify_checksums(directory: PathLike, items: Iterable[str] | None = None, *,
                     fix: str = "") -> bool:
  """Checks the files of a checkpoint against the checksums recorded when it was saved.

  Args:
    directory: a model directory or one step folder of a training workdir.
    items: only check files inside these Orbax items (and the top-level files); all if None.
    fix: what the user should do, appended to the error message.

  Returns:
    True when every file verified; False when the checkpoint has no checksum record (written by
    spinnet_jax before checksums were recorded), after a warning.

  Raises:
    CheckpointIntegrityError: a recorded file is missing, has another size or another SHA-256,
      or the record itself is unreadable. The message names the step, the file and `fix`.
  """
  directory = pathlib.Path(directory)
  what = describe_checkpoint(directory)
  record_path = directory / CHECKSUMS_FILE
  if not record_path.exists():
    logger.warning("%s has no %s (saved before spinnet_jax recorded checksums): its files cannot "
                   "be verified.", what, CHECKSUMS_FILE)
    return False
  try:
    record = json.loads(record_path.read_text())
    recorded = record["files"]
    if record.get("format") != _FORMAT or not isinstance(recorded, dict):
      raise ValueError(f"format {record.get('format')!r}")
  except (ValueError, KeyError, TypeError, AttributeError) as e:
    raise CheckpointIntegrityError(f"{what} is damaged: its checksum record {record_path} is "
                                   f"unreadable ({e}). {fix}".rstrip()) from e
  wanted = None if items is None else set(items)
  problems = []
  for name, entry in recorded.items():
    parts = name.split("/")
    if wanted is not None and len(parts) > 1 and parts[0] not in wanted:
      continue
    path = directory / name
    if not path.is_file():
      problems.append(f"{path} is missing")
    elif path.stat().st_size != entry["bytes"]:
      problems.append(f"{path} has {path.stat().st_size} bytes, {entry['bytes']} when saved "
                      "(truncated or overwritten)")
    elif files.sha256_of(path) != entry["sha256"]:
      problems.append(f"{path} differs from its SHA-256 recorded at save time (the data is "
                      "corrupted)")
  if problems:
    more = f" (and {len(problems) - 1} more damaged files)" if len(problems) > 1 else ""
    raise CheckpointIntegrityError(f"{what} is damaged: {problems[0]}{more}. {fix}".rstrip())
  return True
