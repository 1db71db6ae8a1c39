"""Reading PyTorch zip checkpoints (`torch.save` since 1.6) without torch and without running code.

Such a file is a zip archive holding `<archive>/data.pkl` plus one raw storage per
`<archive>/data/<key>` member. `read_torch_state_dict` reads it with only `zipfile`, a restricted
`pickle.Unpickler` and numpy: the unpickler resolves only the handful of globals a state dict of
tensors uses and refuses everything else, so a malicious file can never run code while it is
read, and every tensor layout is bounds-checked against its storage.
"""

from __future__ import annotations

import collections
import os
import pathlib
import pickle
import sys
import zipfile
from typing import Any

import numpy as np

from spinnet_jax.errors import InputError

_EXPECTED = "expected a PyTorch zip checkpoint such as 3DMatch_best.pkl from the SpinNet release"
# The first object of a legacy (pre-1.6, non-zip) torch.save file.
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


class CheckpointFormatError(InputError):
  """A file is not a PyTorch zip checkpoint holding a plain state dict of tensors."""


# torch's legacy typed-storage class names, as written into data.pkl, and the element type each
# stands for. UntypedStorage (torch >= 2.0) is bytes.
_STORAGE_DTYPES = {
    "DoubleStorage": "float64", "FloatStorage": "float32", "HalfStorage": "float16",
    "BFloat16Storage": "bfloat16", "LongStorage": "int64", "IntStorage": "int32",
    "ShortStorage": "int16", "CharStorage": "int8", "ByteStorage": "uint8", "BoolStorage": "bool",
    "ComplexFloatStorage": "complex64", "ComplexDoubleStorage": "complex128",
    "UntypedStorage": "uint8",
}


class _StorageType:
  """Stands in for a `torch.<X>Storage` class inside data.pkl; only its name is kept."""

  __slots__ = ("name",)

  def __init__(self, name: str):
    self.name = name


def _numpy_dtype(name: str) -> np.dtype:
  if name == "bfloat16":
    import ml_dtypes  # pylint: disable=import-outside-toplevel  # only bf16 checkpoints need it
    return np.dtype(ml_dtypes.bfloat16)
  return np.dtype(name)


def _is_index(value: Any) -> bool:
  return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _rebuild_tensor(storage, storage_offset, size, stride, *unused) -> np.ndarray:
  """numpy version of torch._utils._rebuild_tensor(_v2): a strided view copied out of a storage."""
  del unused  # requires_grad, backward_hooks, metadata: meaningless for numpy arrays.
  if not isinstance(storage, np.ndarray):
    raise CheckpointFormatError(f"a tensor is rebuilt from {type(storage).__name__}, not a storage")
  size, stride = tuple(size), tuple(stride)
  if (not _is_index(storage_offset) or len(size) != len(stride)
      or not all(map(_is_index, size + stride))):
    raise CheckpointFormatError(f"invalid tensor layout: offset {storage_offset!r}, size {size}, "
                                f"stride {stride}")
  if 0 in size:
    return np.empty(size, storage.dtype)
  # as_strided does no bounds checking: reject any layout reaching past the storage, so a
  # malformed file cannot make numpy read foreign memory.
  last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride))
  if last >= storage.size:
    raise CheckpointFormatError(f"tensor (offset {storage_offset}, size {size}, stride {stride}) "
                                f"reaches element {last} of a storage holding {storage.size}")
  view = np.lib.stride_tricks.as_strided(
      storage[storage_offset:], shape=size,
      strides=tuple(s * storage.itemsize for s in stride), writeable=False)
  return np.array(view, order="C", copy=True)


def _rebuild_parameter(data, *unused) -> np.ndarray:
  del unused  # requires_grad, backward_hooks (and state): meaningless for numpy arrays.
  return data


# Globals that do appear in torch files but cannot be read without torch; named in the error.
_UNSUPPORTED_GLOBALS = {
    ("torch.storage", "_load_from_bytes"):
        "it holds a storage pickled with torch.storage._load_from_bytes (a torch object saved "
        "inside another pickle), which needs torch itself to read; re-save the state dict with "
        "torch.save(model.state_dict(), path)",
}

# The only globals a state dict of tensors refers to; all are harmless here because each maps to
# a numpy stand-in or a plain container.
_ALLOWED_GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch", "Size"): tuple,
}


class _StateDictUnpickler(pickle.Unpickler):
  """Unpickles data.pkl, resolving only `_ALLOWED_GLOBALS` and storages read from the archive."""

  def __init__(self, file, read_storage):
    super().__init__(file)
    self._read_storage = read_storage
    self._storages: dict[str, np.ndarray] = {}

  def find_class(self, module: str, name: str):
    if (module, name) in _ALLOWED_GLOBALS:
      return _ALLOWED_GLOBALS[module, name]
    if module == "torch" and name in _STORAGE_DTYPES:
      return _StorageType(name)
    if (module, name) in _UNSUPPORTED_GLOBALS:
      raise CheckpointFormatError(_UNSUPPORTED_GLOBALS[module, name])
    raise CheckpointFormatError(
        f"it refers to the Python global {module}.{name}, which a state dict of tensors never "
        "needs; refusing to resolve it because unpickling it could run arbitrary code")

  def persistent_load(self, pid):
    if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
      raise CheckpointFormatError(f"unknown persistent id {pid!r:.80} (expected a storage record)")
    storage_type, key, _, numel = pid[1:5]
    dtype_name = _STORAGE_DTYPES.get(getattr(storage_type, "name", None))
    if type(storage_type) is not _StorageType or dtype_name is None or not _is_index(numel):
      raise CheckpointFormatError(f"malformed storage record {pid!r:.120}")
    key = str(key)
    if key not in self._storages:
      self._storages[key] = self._read_storage(key, _numpy_dtype(dtype_name), numel)
    return self._storages[key]


def _describe(path: pathlib.Path) -> str:
  """A short account of what a file that is not a checkpoint looks like."""
  size = path.stat().st_size
  with open(path, "rb") as f:
    head = f.read(64)
  if head.startswith(b"PK\x03\x04"):
    return (f"a {size}-byte file that starts like a zip archive but has no readable central "
            "directory: it looks truncated (an interrupted download?)")
  if head.startswith(b"\x93NUMPY"):
    return "a NumPy .npy array (load it with np.load)"
  if head.startswith(b"\x80"):
    try:
      with open(path, "rb") as f:
        # Restricted like any checkpoint read; the legacy magic number is a plain int.
        first = _StateDictUnpickler(f, read_storage=None).load()
    except Exception:  # pylint: disable=broad-except  # any failure just means "not legacy"
      first = None
    if first == _LEGACY_MAGIC:
      return ("a legacy (pre-1.6, non-zip) torch.save file, which is not supported; re-save it "
              "with a current torch: torch.save(torch.load(path), path)")
    return f"a {size}-byte pickle that is not a zip archive"
  if b"\x00" not in head:
    try:
      return f"a text file starting with {head.decode('utf-8')[:40]!r}"
    except UnicodeDecodeError:
      pass
  return f"{size} bytes of binary data starting with {head[:16]!r}"


def _data_pkl_name(archive: zipfile.ZipFile) -> str:
  names = archive.namelist()
  candidates = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
  if len(candidates) == 1:
    return candidates[0]
  if names and all(n.endswith(".npy") for n in names):
    found = "a NumPy .npz archive (load it with np.load)"
  else:
    found = f"a zip archive with {len(names)} members {names[:5]} but no single <archive>/data.pkl"
  raise CheckpointFormatError(f"found {found}")


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """Reads a PyTorch zip checkpoint holding a state dict, without torch and without running code.

  Args:
    path: a file written by `torch.save(model.state_dict(), path)` (torch >= 1.6), such as the
      released 3DMatch_best.pkl / KITTI_best.pkl.

  Returns:
    The tensors as C-contiguous numpy arrays with the checkpoint's dtypes and shapes, in the
    checkpoint's order, keyed by parameter name with a leading `module.` (left by
    `nn.DataParallel`) removed.

  Raises:
    CheckpointFormatError: the file is not such a checkpoint (text, another zip, an .npz, a
      truncated or corrupted download, a legacy torch file), or its pickle refers to anything
      besides tensors and ordered dicts.
    FileNotFoundError: there is no file at `path`.
  """
  path = pathlib.Path(path)
  if not zipfile.is_zipfile(path):
    raise CheckpointFormatError(f"{path}: found {_describe(path)}; {_EXPECTED}.")
  try:
    with zipfile.ZipFile(path) as archive:
      pkl_name = _data_pkl_name(archive)
      prefix = pkl_name[:-len("data.pkl")]
      names = set(archive.namelist())
      # Storages are in the byte order of the machine that saved them. Newer torch records it;
      # files without the record, such as the SpinNet release, are little-endian.
      byteorder = "little"
      if f"{prefix}byteorder" in names:
        byteorder = archive.read(f"{prefix}byteorder").decode("ascii", "replace").strip()
        if byteorder not in ("little", "big"):
          raise CheckpointFormatError(f"unknown byte order {byteorder!r:.20} in {prefix}byteorder")

      def read_storage(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
        member = f"{prefix}data/{key}"
        if member not in names:
          raise CheckpointFormatError(f"storage {member} is missing from the archive")
        raw = archive.read(member)
        if len(raw) != numel * dtype.itemsize:
          raise CheckpointFormatError(f"storage {member} holds {len(raw)} bytes, expected "
                                      f"{numel} x {dtype.itemsize}")
        storage = np.frombuffer(raw, dtype=dtype)
        return storage.byteswap() if byteorder != sys.byteorder else storage

      with archive.open(pkl_name) as f:
        state = _StateDictUnpickler(f, read_storage).load()
  except CheckpointFormatError as e:
    raise CheckpointFormatError(f"{path}: {e}; {_EXPECTED}.") from None
  # A parse boundary: whatever else goes wrong inside a damaged archive (bad CRC, cut-off pickle,
  # wrong argument types) is a property of the file, reported as such.
  except Exception as e:  # pylint: disable=broad-except
    raise CheckpointFormatError(f"{path}: the archive is damaged ({type(e).__name__}: {e}); "
                                f"{_EXPECTED}. Delete the file and download it again.") from e
  return _strip_data_parallel(state, path)


def _strip_data_parallel(state: Any, path: pathlib.Path) -> dict[str, np.ndarray]:
  if not isinstance(state, dict):
    raise CheckpointFormatError(f"{path}: data.pkl holds a {type(state).__name__}, not a state "
                                f"dict; {_EXPECTED} (torch.save(model.state_dict(), path)).")
  arrays = {}
  for key, value in state.items():
    if not isinstance(value, np.ndarray):
      raise CheckpointFormatError(
          f"{path}: entry {key!r} holds {type(value).__name__} {value!r:.40}, not a tensor; "
          f"{_EXPECTED} (reduce a training checkpoint to torch.save(model.state_dict(), path)).")
    name = key[len("module."):] if key.startswith("module.") else key
    if name in arrays:
      raise CheckpointFormatError(f"{path}: both {key!r} and {name!r} are present; cannot strip "
                                  "the nn.DataParallel 'module.' prefix unambiguously.")
    arrays[name] = value
  return arrays
