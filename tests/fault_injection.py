"""Faults injected into files on disk, for the integrity tests and benchmarks/storage/faults.py.

Each function damages one file or folder the way real accidents do (a flipped bit, a cut-off
copy, a lost file, garbage written over metadata) and returns the path it damaged.
"""

from __future__ import annotations

import pathlib
import shutil


def array_files(item_dir: pathlib.Path) -> list[pathlib.Path]:
  """The data files of an Orbax array item (largest first): where the array bytes live."""
  files = [p for p in (item_dir / "ocdbt.process_0" / "d").iterdir() if p.is_file()]
  return sorted(files, key=lambda p: -p.stat().st_size)


def flip_bytes(path: pathlib.Path, count: int = 1, *, at: float = 0.5) -> pathlib.Path:
  """XORs `count` consecutive bytes at fraction `at` of the file with 0xFF."""
  data = bytearray(path.read_bytes())
  start = min(int(len(data) * at), len(data) - count)
  for i in range(start, start + count):
    data[i] ^= 0xFF
  path.write_bytes(bytes(data))
  return path


def truncate(path: pathlib.Path, fraction: float = 0.5) -> pathlib.Path:
  """Cuts a file to `fraction` of its bytes (an interrupted copy)."""
  data = path.read_bytes()
  path.write_bytes(data[:int(len(data) * fraction)])
  return path


def remove(path: pathlib.Path) -> pathlib.Path:
  """Deletes a file or a whole folder."""
  if path.is_dir():
    shutil.rmtree(path)
  else:
    path.unlink()
  return path


def garble(path: pathlib.Path) -> pathlib.Path:
  """Overwrites a (JSON) file with text that does not parse."""
  path.write_text('{"format": "spinnet_jax.model/1", "preset": {"na')
  return path


def step_faults(step_dir: pathlib.Path) -> dict:
  """Named faults of one training step folder: name -> function doing it, returning the path."""
  return {
      "model array byte flip": lambda: flip_bytes(array_files(step_dir / "model")[0]),
      "model array 16-byte flip": lambda: flip_bytes(array_files(step_dir / "model")[0], 16),
      "optimizer state byte flip": lambda: flip_bytes(array_files(step_dir / "train_state")[0]),
      "truncated data file": lambda: truncate(array_files(step_dir / "model")[0]),
      "missing data file": lambda: remove(array_files(step_dir / "model")[0]),
      "missing manifest": lambda: remove(step_dir / "model" / "manifest.ocdbt"),
      "garbled metadata": lambda: garble(step_dir / "metadata" / "metadata"),
      "missing train_state/": lambda: remove(step_dir / "train_state"),
  }
