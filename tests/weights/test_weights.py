"""Tests of the torch-free checkpoint reader (spinnet_jax.weights.torch_checkpoint) and the weights
cache.

No test reaches the internet: an autouse fixture points the download URL at a local port that
refuses connections and disables proxies, and the download tests use a local http.server.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import http.server
import io
import logging
import os
import pathlib
import pickle
import shutil
import socket
import threading
import time
import urllib.request
import zipfile

import numpy as np
import pytest

from spinnet_jax.weights import released, torch_checkpoint

OFFICIAL_NPZ = {"3DMatch_best.pkl": "spinnet_3dmatch_official.npz",
                "KITTI_best.pkl": "spinnet_kitti_official.npz"}


# ----------------------------------------------------------------------------------------------
# Writing small torch-format checkpoints without torch. Stand-ins defined here are pickled, then
# their GLOBAL opcodes (plain text at protocol 2) are renamed to the torch globals they mimic.

class FloatStorage:
  """Stand-in for torch.FloatStorage."""


class LongStorage:
  """Stand-in for torch.LongStorage."""


def _rebuild_tensor_v2(*args):
  raise AssertionError("stand-in for torch._utils._rebuild_tensor_v2; never called")


def _load_from_bytes(*args):
  raise AssertionError("stand-in for torch.storage._load_from_bytes; never called")


_TORCH_NAMES = {"FloatStorage": "torch", "LongStorage": "torch",
                "_rebuild_tensor_v2": "torch._utils", "_load_from_bytes": "torch.storage"}


@dataclasses.dataclass(frozen=True)
class _StorageRef:
  storage_type: type
  key: str
  numel: int


@dataclasses.dataclass(frozen=True)
class _Tensor:
  storage: _StorageRef
  offset: int
  size: tuple
  stride: tuple

  def __reduce__(self):
    return (_rebuild_tensor_v2,
            (self.storage, self.offset, self.size, self.stride, False, collections.OrderedDict()))


class _TorchLikePickler(pickle.Pickler):

  def persistent_id(self, obj):
    if isinstance(obj, _StorageRef):
      return ("storage", obj.storage_type, obj.key, "cpu", obj.numel)
    return None


def _torch_pickle(obj) -> bytes:
  buffer = io.BytesIO()
  _TorchLikePickler(buffer, protocol=2).dump(obj)
  data = buffer.getvalue()
  for name, module in _TORCH_NAMES.items():
    data = data.replace(f"c{__name__}\n{name}\n".encode(), f"c{module}\n{name}\n".encode())
  return data


def _write_zip(path: pathlib.Path, members: dict[str, bytes]) -> pathlib.Path:
  with zipfile.ZipFile(path, "w") as archive:
    for name, data in members.items():
      archive.writestr(name, data)
  return path


def _write_checkpoint(path, data_pkl: bytes, storages: dict[str, bytes], **extra) -> pathlib.Path:
  members = {"archive/data.pkl": data_pkl, "archive/version": b"3\n"}
  members.update({f"archive/data/{key}": raw for key, raw in storages.items()})
  members.update({f"archive/{name}": raw for name, raw in extra.items()})
  return _write_zip(path, members)


def _touch(path):
  """A side effect a malicious pickle could trigger; the test checks that it never happens."""
  pathlib.Path(path).touch()


@dataclasses.dataclass
class _Malicious:
  func: object
  args: tuple

  def __reduce__(self):
    return (self.func, self.args)


# ----------------------------------------------------------------------------------------------
# Reading checkpoints.

@pytest.mark.parametrize("pkl_name", sorted(OFFICIAL_NPZ))
def test_official_checkpoints_match_shared_npz_bit_for_bit(shared_dir, pkl_name):
  state = torch_checkpoint.read_torch_state_dict(shared_dir / "weights" / pkl_name)
  with np.load(shared_dir / "weights" / OFFICIAL_NPZ[pkl_name]) as ref:
    assert list(state) == list(ref.files)  # same keys, same order, 'module.' stripped
    for key in ref.files:
      expected = ref[key]
      assert state[key].dtype == expected.dtype, key
      assert state[key].shape == expected.shape, key
      assert state[key].tobytes() == expected.tobytes(), key
  assert len(state) == 64
  tracked = state["bn_xyz_raising.num_batches_tracked"]
  assert tracked.dtype == np.int64 and tracked.shape == ()
  assert all(a.flags.c_contiguous and a.flags.writeable for a in state.values())


def test_strided_views_offsets_shared_storage_and_scalars(tmp_path):
  base = np.arange(24, dtype=np.float32)
  floats = _StorageRef(FloatStorage, "0", 24)
  longs = _StorageRef(LongStorage, "1", 1)
  state = collections.OrderedDict([
      ("module.transposed", _Tensor(floats, 2, (3, 4), (1, 3))),
      ("module.whole", _Tensor(floats, 0, (24,), (1,))),
      ("module.count", _Tensor(longs, 0, (), ())),
      ("unprefixed.empty", _Tensor(floats, 5, (0, 3), (3, 1))),
  ])
  path = _write_checkpoint(tmp_path / "c.pkl", _torch_pickle(state),
                           {"0": base.astype("<f4").tobytes(),
                            "1": np.array([7], "<i8").tobytes()})
  got = torch_checkpoint.read_torch_state_dict(path)
  assert list(got) == ["transposed", "whole", "count", "unprefixed.empty"]
  rows, cols = np.arange(3)[:, None], np.arange(4)[None, :]
  np.testing.assert_array_equal(got["transposed"], base[2 + rows + 3 * cols])
  assert got["transposed"].flags.c_contiguous
  np.testing.assert_array_equal(got["whole"], base)
  assert got["count"].dtype == np.int64 and got["count"].shape == () and got["count"] == 7
  assert got["unprefixed.empty"].shape == (0, 3)


def test_big_endian_storages_are_byte_swapped(tmp_path):
  values = np.array([1.5, -2.25, 3e-39], np.float32)
  state = {"w": _Tensor(_StorageRef(FloatStorage, "0", 3), 0, (3,), (1,))}
  path = _write_checkpoint(tmp_path / "c.pkl", _torch_pickle(state),
                           {"0": values.astype(">f4").tobytes()}, byteorder=b"big")
  got = torch_checkpoint.read_torch_state_dict(path)["w"]
  assert got.dtype == np.float32
  assert got.tobytes() == values.tobytes()


@pytest.mark.parametrize("tensor,storages,message", [
    (_Tensor(_StorageRef(FloatStorage, "0", 4), 1, (2, 2), (2, 1)), {"0": bytes(16)},
     "reaches element 4 of a storage holding 4"),
    (_Tensor(_StorageRef(FloatStorage, "0", 4), 0, (4,), (1,)), {},
     "storage archive/data/0 is missing"),
    (_Tensor(_StorageRef(FloatStorage, "0", 4), 0, (4,), (1,)), {"0": bytes(12)},
     "holds 12 bytes, expected 4 x 4"),
    (_Tensor(_StorageRef(FloatStorage, "0", 4), 0, (2,), (-1,)), {"0": bytes(16)},
     "invalid tensor layout"),
], ids=["out-of-bounds", "missing-storage", "short-storage", "negative-stride"])
def test_inconsistent_tensor_records_are_rejected(tmp_path, tensor, storages, message):
  path = _write_checkpoint(tmp_path / "c.pkl", _torch_pickle({"w": tensor}), storages)
  with pytest.raises(torch_checkpoint.CheckpointFormatError, match=message) as info:
    torch_checkpoint.read_torch_state_dict(path)
  assert str(path) in str(info.value)


@pytest.mark.parametrize("make_payload", [
    lambda sentinel: _Malicious(_touch, (str(sentinel),)),
    lambda sentinel: _Malicious(os.system, (f"touch {sentinel}",)),
], ids=["python-function", "os.system"])
def test_forbidden_global_is_rejected_and_never_run(tmp_path, make_payload):
  sentinel = tmp_path / "executed"
  payload = make_payload(sentinel)
  # The payload is inside a perfectly shaped state dict, as an attacker would place it.
  data_pkl = _torch_pickle(collections.OrderedDict([("module.w", payload)]))
  path = _write_checkpoint(tmp_path / "evil.pkl", data_pkl, {})
  with pytest.raises(torch_checkpoint.CheckpointFormatError) as info:
    torch_checkpoint.read_torch_state_dict(path)
  func = payload.func
  assert f"{func.__module__}.{func.__name__}" in str(info.value)
  assert "arbitrary code" in str(info.value)
  assert not sentinel.exists()


def test_forbidden_global_payload_is_live_under_plain_pickle(tmp_path):
  # Control for the test above: the same payload does run when unpickled without restrictions.
  sentinel = tmp_path / "executed"
  pickle.loads(pickle.dumps(_Malicious(_touch, (str(sentinel),)), protocol=2))
  assert sentinel.exists()


def test_storage_pickled_inside_a_pickle_is_not_supported(tmp_path):
  data_pkl = _torch_pickle({"w": _Malicious(_load_from_bytes, (b"\x80\x02.",))})
  path = _write_checkpoint(tmp_path / "c.pkl", data_pkl, {})
  with pytest.raises(torch_checkpoint.CheckpointFormatError,
                     match=r"torch\.storage\._load_from_bytes.*torch\.save\(model\.state_dict"):
    torch_checkpoint.read_torch_state_dict(path)


@pytest.mark.parametrize("obj,message", [
    ([1, 2], "holds a list, not a state dict"),
    ({"epoch": 3}, "entry 'epoch' holds int 3, not a tensor"),
])
def test_pickles_that_are_not_state_dicts_are_rejected(tmp_path, obj, message):
  path = _write_checkpoint(tmp_path / "c.pkl", _torch_pickle(obj), {})
  with pytest.raises(torch_checkpoint.CheckpointFormatError, match=message):
    torch_checkpoint.read_torch_state_dict(path)


def _assert_format_error(path, *fragments):
  with pytest.raises(torch_checkpoint.CheckpointFormatError) as info:
    torch_checkpoint.read_torch_state_dict(path)
  message = str(info.value)
  assert isinstance(info.value, ValueError)
  for fragment in (str(path), "expected a PyTorch zip checkpoint such as 3DMatch_best.pkl",
                   *fragments):
    assert fragment in message, (fragment, message)


def test_text_file_is_rejected(tmp_path):
  path = tmp_path / "notes.pkl"
  path.write_text("these are not weights\n")
  _assert_format_error(path, "a text file starting with 'these are not weights")


def test_unrelated_zip_is_rejected(tmp_path):
  path = _write_zip(tmp_path / "random.zip", {"readme.txt": b"hello", "a/b.bin": b"\x00" * 8})
  _assert_format_error(path, "a zip archive with 2 members", "no single <archive>/data.pkl")


def test_npz_is_rejected_with_a_hint(tmp_path):
  path = tmp_path / "weights.npz"
  np.savez(path, w=np.zeros(3))
  _assert_format_error(path, "a NumPy .npz archive (load it with np.load)")


def test_legacy_torch_file_is_named_as_such(tmp_path):
  path = tmp_path / "legacy.pkl"
  # What torch.save(..., _use_new_zipfile_serialization=False) writes first: magic, protocol.
  magic = 0x1950A86A20F9469CFC6C
  path.write_bytes(pickle.dumps(magic, protocol=2) + pickle.dumps(1001, protocol=2))
  _assert_format_error(path, "legacy (pre-1.6, non-zip) torch.save file")


def test_truncated_checkpoint_is_rejected(shared_dir, tmp_path):
  data = (shared_dir / "weights" / "3DMatch_best.pkl").read_bytes()
  path = tmp_path / "3DMatch_best.pkl"
  path.write_bytes(data[:len(data) // 2])
  _assert_format_error(path, "looks truncated")


def test_corrupted_storage_fails_the_zip_crc(shared_dir, tmp_path):
  path = tmp_path / "3DMatch_best.pkl"
  shutil.copy(shared_dir / "weights" / "3DMatch_best.pkl", path)
  with zipfile.ZipFile(path) as archive:
    info = max(archive.infolist(), key=lambda i: i.file_size)  # a big storage member
  data = bytearray(path.read_bytes())
  name_len = int.from_bytes(data[info.header_offset + 26:info.header_offset + 28], "little")
  extra_len = int.from_bytes(data[info.header_offset + 28:info.header_offset + 30], "little")
  data[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0xFF
  path.write_bytes(bytes(data))
  _assert_format_error(path, "the archive is damaged", "Bad CRC-32", "download it again")


# ----------------------------------------------------------------------------------------------
# The table, the cache folder and downloads.

@pytest.fixture
def refused_url():
  """A base URL on 127.0.0.1 whose port is bound but not listening, so connections are refused."""
  with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    yield f"http://127.0.0.1:{sock.getsockname()[1]}/weights"


@pytest.fixture(autouse=True)
def never_the_internet(monkeypatch, refused_url):
  """Every test downloads from a refusing local port unless it serves files itself."""
  monkeypatch.setenv(released.WEIGHTS_URL_ENV, refused_url)
  for name in ("no_proxy", "NO_PROXY"):  # a configured proxy must not see local requests either
    monkeypatch.setenv(name, "*")


@pytest.fixture
def urlopen_calls(monkeypatch):
  """Records every URL weights/released.py opens (still opening it)."""
  calls = []
  real = urllib.request.urlopen

  def spy(url, *args, **kwargs):
    calls.append(url)
    return real(url, *args, **kwargs)

  monkeypatch.setattr(released.urllib.request, "urlopen", spy)
  return calls


class _QuietHandler(http.server.SimpleHTTPRequestHandler):

  def log_message(self, *args):
    pass


@pytest.fixture
def served(tmp_path, monkeypatch):
  """A folder served over HTTP on 127.0.0.1, set as the weights base URL."""
  folder = tmp_path / "served"
  folder.mkdir()
  server = http.server.ThreadingHTTPServer(
      ("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(folder)))
  thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
  thread.start()
  monkeypatch.setenv(released.WEIGHTS_URL_ENV, f"http://127.0.0.1:{server.server_address[1]}/")
  yield folder
  server.shutdown()
  server.server_close()
  thread.join()


@pytest.fixture
def cache(tmp_path, monkeypatch):
  home = tmp_path / "cache"  # not created: fetching must create it
  monkeypatch.setenv(released.HOME_ENV, str(home))
  return home


def test_table_matches_the_shared_release_files(shared_dir):
  for entry in released.OFFICIAL_WEIGHTS.values():
    assert released.sha256_file(shared_dir / "weights" / entry.filename) == entry.sha256
  assert released.OFFICIAL_WEIGHTS["KITTI"].default_url == (
      "https://raw.githubusercontent.com/QingyongHu/SpinNet/"
      "5581e7d184bc3b4d525d5b5e58777ea04dfdc9ab/pre-trained_models/KITTI_best.pkl")


def test_url_override_appends_the_file_name(monkeypatch):
  monkeypatch.setenv(released.WEIGHTS_URL_ENV, "http://mirror.invalid/spinnet/")
  assert (released.OFFICIAL_WEIGHTS["3DMatch"].url
          == "http://mirror.invalid/spinnet/3DMatch_best.pkl")
  monkeypatch.delenv(released.WEIGHTS_URL_ENV)
  assert (released.OFFICIAL_WEIGHTS["3DMatch"].url
          == released.OFFICIAL_WEIGHTS["3DMatch"].default_url)


def test_cache_dir_default_and_override(monkeypatch, tmp_path):
  monkeypatch.delenv(released.HOME_ENV, raising=False)
  monkeypatch.setenv("HOME", str(tmp_path))
  assert released.cache_dir() == tmp_path / ".cache" / "spinnet_jax"
  monkeypatch.setenv(released.HOME_ENV, "~/weights")
  assert released.cache_dir() == tmp_path / "weights"


def test_sha256_file(tmp_path):
  path = tmp_path / "f"
  path.write_bytes(b"x" * (3 << 20) + b"tail")  # spans several read chunks
  assert released.sha256_file(path) == hashlib.sha256(path.read_bytes()).hexdigest()


def test_unknown_name_lists_the_choices():
  with pytest.raises(ValueError, match=r"'3DMatch' \(3DMatch_best.pkl\), 'KITTI'"):
    released.fetch_official_weights("ETH")


def test_cache_hit_makes_no_request(weights_home, monkeypatch, urlopen_calls):
  monkeypatch.setenv(released.HOME_ENV, str(weights_home))
  for name, filename in [("3DMatch", "3DMatch_best.pkl"), ("kitti", "KITTI_best.pkl"),
                         ("KITTI_best.pkl", "KITTI_best.pkl")]:
    assert released.fetch_official_weights(name) == weights_home / filename
  assert len(released.load_official_state_dict("3dmatch", download=False)) == 64
  assert urlopen_calls == []


def test_missing_file_without_download_says_where_to_put_it(cache, urlopen_calls):
  with pytest.raises(released.WeightsUnavailableError) as info:
    released.fetch_official_weights("KITTI", download=False)
  message = str(info.value)
  assert str(cache / "KITTI_best.pkl") in message and released.HOME_ENV in message
  assert released.OFFICIAL_WEIGHTS["KITTI"].default_url in message
  assert urlopen_calls == []


def test_download_verifies_and_caches(shared_dir, served, cache, caplog, urlopen_calls):
  shutil.copy(shared_dir / "weights" / "3DMatch_best.pkl", served)
  caplog.set_level(logging.INFO, logger=released.__name__)
  path = released.fetch_official_weights("3dmatch")
  assert path == cache / "3DMatch_best.pkl"
  assert released.sha256_file(path) == released.OFFICIAL_WEIGHTS["3DMatch"].sha256
  assert sorted(p.name for p in cache.iterdir()) == ["3DMatch_best.pkl"]  # no temp file left
  assert "Downloading" in caplog.text and "SHA-256 verified" in caplog.text
  assert released.fetch_official_weights("3DMatch") == path  # now a cache hit
  assert len(urlopen_calls) == 1


def test_cached_file_with_wrong_hash(shared_dir, served, cache, caplog):
  shutil.copy(shared_dir / "weights" / "KITTI_best.pkl", served)
  cache.mkdir()
  stale = cache / "KITTI_best.pkl"
  stale.write_bytes(b"half a download")
  with pytest.raises(released.WeightsUnavailableError, match="expected 9301fec4") as info:
    released.fetch_official_weights("KITTI", download=False)
  assert str(stale) in str(info.value)
  assert stale.read_bytes() == b"half a download"  # download=False touches nothing
  caplog.set_level(logging.WARNING, logger=released.__name__)
  assert released.fetch_official_weights("KITTI") == stale
  assert released.sha256_file(stale) == released.OFFICIAL_WEIGHTS["KITTI"].sha256
  assert "downloading it again" in caplog.text


def test_corrupted_download_is_discarded(served, cache):
  (served / "3DMatch_best.pkl").write_bytes(b"not the released checkpoint")
  with pytest.raises(released.WeightsUnavailableError, match="has SHA-256") as info:
    released.fetch_official_weights("3DMatch")
  assert str(cache / "3DMatch_best.pkl") in str(info.value)
  assert list(cache.iterdir()) == []


def test_http_404_says_which_url_failed(served, cache):
  with pytest.raises(released.WeightsUnavailableError) as info:
    released.fetch_official_weights("KITTI")
  message = str(info.value)
  assert released.OFFICIAL_WEIGHTS["KITTI"].url in message and "404" in message
  assert str(cache / "KITTI_best.pkl") in message
  assert list(cache.iterdir()) == []


def test_connection_refused(cache, refused_url):
  with pytest.raises(released.WeightsUnavailableError) as info:
    released.fetch_official_weights("3DMatch")
  message = str(info.value)
  assert f"{refused_url}/3DMatch_best.pkl" in message and "refused" in message.lower()
  assert str(cache / "3DMatch_best.pkl") in message
  assert list(cache.iterdir()) == []


def test_server_that_never_answers_times_out(cache, monkeypatch):
  monkeypatch.setattr(released, "_TIMEOUT_S", 0.2)
  with socket.socket() as sock:  # listens (the kernel completes the handshake) but never replies
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    monkeypatch.setenv(released.WEIGHTS_URL_ENV, f"http://127.0.0.1:{sock.getsockname()[1]}")
    with pytest.raises(released.WeightsUnavailableError, match="timed out") as info:
      released.fetch_official_weights("3DMatch")
  assert str(cache / "3DMatch_best.pkl") in str(info.value)
  assert list(cache.iterdir()) == []


def test_download_is_readable_by_every_user_of_a_shared_cache(shared_dir, served, cache):
  shutil.copy(shared_dir / "weights" / "KITTI_best.pkl", served)
  path = released.fetch_official_weights("KITTI")
  assert path.stat().st_mode & 0o777 == 0o644


def test_stale_part_files_are_removed(weights_home, tmp_path, monkeypatch):
  home = pathlib.Path(shutil.copytree(weights_home, tmp_path / "home"))
  monkeypatch.setenv(released.HOME_ENV, str(home))
  stale, fresh = home / ".KITTI_best.pkl.abc123.part", home / ".KITTI_best.pkl.def456.part"
  for part in (stale, fresh):
    part.write_bytes(b"half a download")
  old = time.time() - 2 * 3600
  os.utime(stale, (old, old))
  assert released.fetch_official_weights("KITTI", download=False) == home / "KITTI_best.pkl"
  assert not stale.exists()
  assert fresh.exists()  # may belong to a download running in another process


def test_unwritable_cache_says_what_to_do(served, tmp_path, monkeypatch, urlopen_calls):
  blocker = tmp_path / "a_file"
  blocker.write_text("not a folder")
  monkeypatch.setenv(released.HOME_ENV, str(blocker / "cache"))  # cannot be created: a file
  with pytest.raises(released.WeightsUnavailableError) as info:
    released.fetch_official_weights("3DMatch")
  message = str(info.value)
  assert f"Cannot write the SpinNet 3DMatch weights into the cache folder {blocker / 'cache'}" \
      in message
  assert f"set {released.HOME_ENV} to a folder you can write" in message
  assert released.OFFICIAL_WEIGHTS["3DMatch"].default_url in message
  assert urlopen_calls == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_cache_folder(served, tmp_path, monkeypatch):
  home = tmp_path / "ro"
  home.mkdir(mode=0o555)
  monkeypatch.setenv(released.HOME_ENV, str(home))
  with pytest.raises(released.WeightsUnavailableError,
                     match="PermissionError.*folder you can write"):
    released.fetch_official_weights("KITTI")


# ----------------------------------------------------------------------------------------------
# Which preset weights given by path get: the file's SHA-256 decides for official files.


def test_official_file_under_another_name_gets_its_own_preset(shared_dir, tmp_path, caplog):
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  disguised = tmp_path / "3DMatch_best.pkl"
  shutil.copy(shared_dir / "weights" / "KITTI_best.pkl", disguised)
  caplog.set_level(logging.INFO, logger=model_lib.__name__)
  assert model_lib.load_pretrained(disguised).preset.name == "kitti"
  assert "official KITTI_best.pkl weights (by its SHA-256)" in caplog.text
  assert model_lib.load_pretrained(disguised, preset="3dmatch").preset.name == "3dmatch"


def test_other_file_gets_the_preset_its_name_says_with_a_note(shared_dir, tmp_path, caplog):
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  state = torch_checkpoint.read_torch_state_dict(shared_dir / "weights" / "KITTI_best.pkl")
  retrained = tmp_path / "my_kitti_finetune.pkl"
  shutil.copy(shared_dir / "weights" / "KITTI_best.pkl", retrained)
  with open(retrained, "ab") as f:
    f.write(b"\0")  # another SHA-256; zip readers ignore trailing bytes
  assert len(torch_checkpoint.read_torch_state_dict(retrained)) == len(state)
  caplog.set_level(logging.INFO, logger=model_lib.__name__)
  assert model_lib.load_pretrained(retrained).preset.name == "kitti"
  assert "not an official release file" in caplog.text and "preset=" in caplog.text
  unnamed = tmp_path / "weights.pkl"
  shutil.copy(retrained, unnamed)
  with pytest.raises(ValueError, match="names neither release; pass preset="):
    model_lib.load_pretrained(unnamed)
