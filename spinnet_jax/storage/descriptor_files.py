"""The one descriptor file format: keypoints, descriptors and their checksum in an .npz.

`spinnet-describe` writes one per cloud (with metadata: the model, preset, keypoint rule, seed,
version) and the descriptor cache one per entry; both read them back through `check`, which
verifies what a damaged or foreign file would get wrong: the fields, the shapes ((K, 3) keypoints,
(K, D) descriptors), finite values and the SHA-256 recorded over both arrays (their shapes,
dtypes and bytes). Files are written through `spinnet_jax.files`, so a reader never sees a part.
"""

from __future__ import annotations

import hashlib
import zipfile

import numpy as np

from spinnet_jax import files


class DescriptorFileError(ValueError):
  """A descriptor file that does not verify; the message says what is wrong."""


def checksum(keypoints: np.ndarray, descriptors: np.ndarray) -> str:
  """The SHA-256 over both arrays' shapes, dtypes and bytes."""
  h = hashlib.sha256()
  for array in (keypoints, descriptors):
    h.update(str(array.shape).encode() + str(array.dtype).encode())
    h.update(np.ascontiguousarray(array).tobytes())
  return h.hexdigest()


def _metadata_value(value) -> np.ndarray:
  """Numbers stay numbers (a seed is 0, not "0"); everything else is stored as text."""
  if isinstance(value, (bool, np.bool_)):
    return np.asarray(str(value))
  if isinstance(value, (int, np.integer)):
    return np.asarray(value, np.int64)
  return np.asarray(str(value))


def write(path, keypoints: np.ndarray, descriptors: np.ndarray, **metadata) -> None:
  """Writes one descriptor file (atomically); `metadata` values are stored as numbers or text."""
  files.write_npz(path, keypoints=keypoints, descriptors=descriptors,
                  checksum=checksum(keypoints, descriptors),
                  **{k: _metadata_value(v) for k, v in metadata.items()})


def check(path, *, num_keypoints=None, required=()) -> dict:
  """The verified contents of a descriptor file: arrays, metadata as str or int.

  Args:
    path: the .npz.
    num_keypoints: the keypoint count the caller expects (None: any).
    required: metadata fields that must be present.

  Raises:
    DescriptorFileError: saying what is wrong (unreadable, a field missing, shapes, non-finite
      values, a checksum that does not match).
  """
  try:
    with np.load(path, allow_pickle=False) as data:
      out = {k: str(data[k]) if data[k].dtype.kind == "U" else
             (int(data[k]) if data[k].ndim == 0 and data[k].dtype.kind == "i" else data[k])
             for k in data.files}
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
    raise DescriptorFileError(f"unreadable ({type(e).__name__}: {e})") from e
  missing = [f for f in ("keypoints", "descriptors", "checksum", *required) if f not in out]
  if missing:
    raise DescriptorFileError(f"fields {missing} are missing")
  kp, desc = out["keypoints"], out["descriptors"]
  if (kp.ndim != 2 or kp.shape[1] != 3 or desc.ndim != 2 or desc.shape[0] != kp.shape[0]
      or (num_keypoints is not None and kp.shape[0] != num_keypoints)):
    want = "" if num_keypoints is None else f", expected {num_keypoints} keypoints"
    raise DescriptorFileError(f"shapes keypoints {kp.shape}, descriptors {desc.shape} do not "
                              f"agree{want}")
  if not (np.isfinite(kp).all() and np.isfinite(desc).all()):
    bad = int((~np.isfinite(desc)).sum() + (~np.isfinite(kp)).sum())
    raise DescriptorFileError(f"{bad} non-finite values")
  if checksum(kp, desc) != str(out["checksum"]):
    raise DescriptorFileError("the arrays differ from the SHA-256 recorded when it was written")
  return out
