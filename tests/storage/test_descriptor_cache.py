"""The evaluation's descriptor cache: entries grow with the keypoint count, keep their key when
code moves, and damaged or poisoned entries are recomputed, never used."""

from __future__ import annotations

import logging
import threading
import zipfile

import numpy as np
import pytest

from spinnet_jax.storage import descriptor_cache
from spinnet_jax.storage.backends import DescriptorBackend


class _Counting:
  """A deterministic descriptor that counts its calls."""

  def __call__(self, points, keypoints, seed):
    self.calls += 1
    self.rows.append(len(keypoints))
    # Each keypoint's descriptor depends on it and the seed only, as SpinNet's do.
    return np.stack([np.random.default_rng([seed, *np.abs(k * 1e6).astype(np.int64)]).normal(
        size=8) for k in np.asarray(keypoints)]).astype(np.float32)

  def __init__(self):
    self.calls = 0
    self.rows = []


@pytest.fixture
def setup(tmp_path):
  describe = _Counting()
  backend = DescriptorBackend(identity="test:v1", describe=describe, name="test")
  cache = descriptor_cache.DescriptorCache(tmp_path)
  rng = np.random.default_rng(0)
  points, keypoints = rng.normal(size=(50, 3)), rng.normal(size=(6, 3))
  first = cache.get_or_compute(backend, points, keypoints, 3)
  (path,) = (tmp_path / "test").glob("*.npz")
  return cache, backend, describe, (points, keypoints, 3), first, path


def _poison(path, descriptors):
  """Rewrites an entry's descriptors, keeping its recorded shape and checksum."""
  with np.load(path) as f:
    fields = {k: f[k] for k in f.files}
  fields["descriptors"] = descriptors
  np.savez(path, **fields)


def _bad_crc(path):
  with zipfile.ZipFile(path) as archive:
    info = archive.getinfo("descriptors.npy")
  data = bytearray(path.read_bytes())
  data[info.header_offset + 30 + len(info.filename) + 200] ^= 0xFF  # inside the stored array
  path.write_bytes(bytes(data))


FAULTS = {
    "nan": lambda path, d: _poison(path, np.full_like(d, np.nan)),
    "random": lambda path, d: _poison(path, np.random.default_rng(1).normal(size=d.shape)
                                      .astype(np.float32)),
    "shape": lambda path, d: _poison(path, d[:3]),
    "zero bytes": lambda path, d: path.write_bytes(b""),
    "bad zip": lambda path, d: path.write_bytes(b"PK\x03\x04 not really a zip"),
    "bad crc": lambda path, d: _bad_crc(path),
}


def test_hit_uses_the_entry(setup):
  cache, backend, describe, args, first, _ = setup
  np.testing.assert_array_equal(cache.get_or_compute(backend, *args), first)
  assert describe.calls == 1 and cache.hits == 1


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_damaged_entry_is_recomputed_with_a_warning(setup, caplog, fault):
  cache, backend, describe, args, first, path = setup
  FAULTS[fault](path, first)
  caplog.set_level(logging.WARNING, logger=descriptor_cache.__name__)
  again = cache.get_or_compute(backend, *args)
  np.testing.assert_array_equal(again, first)
  assert describe.calls == 2 and cache.recomputed == 1 and cache.hits == 0
  assert str(path) in caplog.text and "recomputing" in caplog.text
  # The entry was replaced by a good one: the next read is a hit.
  np.testing.assert_array_equal(cache.get_or_compute(backend, *args), first)
  assert describe.calls == 2 and cache.hits == 1


def test_key_covers_the_code_but_not_the_release_number(setup, monkeypatch):
  """A release that changes nothing the descriptors depend on keeps the cache; code does not."""
  cache, backend, _, args, _, _ = setup
  key = cache.key(backend, *args)
  monkeypatch.setattr(descriptor_cache, "package_version", lambda: "99.0")
  assert cache.key(backend, *args) == key
  monkeypatch.setattr(descriptor_cache, "code_fingerprint", lambda name: "edited")
  assert cache.key(backend, *args) != key


def test_code_fingerprint_files_exist():
  """The fingerprint hashes "(missing)" for a file it cannot find: a moved module must be named."""
  for names in descriptor_cache._CODE_FOR_BACKEND.values():  # pylint: disable=protected-access
    for name in names:
      assert (descriptor_cache._PACKAGE / name).is_file(), name  # pylint: disable=protected-access


def _module_of(target: str) -> str:
  return target.replace("spinnet_jax.", "", 1).replace(".", "/") + ".py"


def test_every_module_the_describing_code_imports_is_fingerprinted_or_decides_nothing():
  """A module the descriptor code comes to import (a new helper, a split) must be fingerprinted,
  or it could change descriptors without invalidating the cache (descriptor/padding.py was
  missing before this test)."""
  import ast  # pylint: disable=g-import-not-at-top
  package = descriptor_cache._PACKAGE  # pylint: disable=protected-access
  listed = set(descriptor_cache._CODE_FOR_BACKEND["spinnet"])  # pylint: disable=protected-access
  neutral = set(descriptor_cache._DECIDES_NOTHING)  # pylint: disable=protected-access
  missing = set()
  for name in listed:
    for node in ast.walk(ast.parse((package / name).read_text())):
      targets = []
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(
          "spinnet_jax"):
        targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
      elif isinstance(node, ast.Import):
        targets = [a.name for a in node.names if a.name.startswith("spinnet_jax")]
      for target in targets:
        module = _module_of(target)
        if (package / module).is_file() and module not in listed | neutral:
          missing.add(f"{name} imports {module}")
  assert not missing, sorted(missing)


_SOURCE = '''"""A module."""

import numpy as np


def scale(x: np.ndarray, factor: float = 2.0) -> np.ndarray:
  """Doubles x."""
  return x * factor  # the only line that computes


def shift(x):
  return x + 1
'''


def _fingerprint(tmp_path, monkeypatch, files: dict) -> str:
  root = tmp_path / str(len(list(tmp_path.iterdir())))
  for name, text in files.items():
    (root / name).parent.mkdir(parents=True, exist_ok=True)
    (root / name).write_text(text)
  monkeypatch.setattr(descriptor_cache, "_PACKAGE", root)
  monkeypatch.setitem(descriptor_cache._CODE_FOR_BACKEND,  # pylint: disable=protected-access
                      "toy", tuple(files))
  descriptor_cache.code_fingerprint.cache_clear()
  try:
    return descriptor_cache.code_fingerprint("toy")
  finally:
    descriptor_cache.code_fingerprint.cache_clear()


def test_code_fingerprint_follows_what_computes_not_where_it_lives(tmp_path, monkeypatch):
  fp = lambda files: _fingerprint(tmp_path, monkeypatch, files)  # noqa: E731
  before = fp({"a.py": _SOURCE})
  # Comments, docstrings, imports, annotations and line wrapping compute nothing.
  edited = (_SOURCE.replace("# the only line that computes", "# computes")
            .replace('"""Doubles x."""', '"""Multiplies x by factor."""')
            .replace("import numpy as np", "import numpy as np\nimport math")
            .replace("def scale(x: np.ndarray, factor: float = 2.0) -> np.ndarray:",
                     "def scale(x,\n          factor=2.0):"))
  assert fp({"a.py": edited}) == before
  # Moving a function into another fingerprinted module (a split, a rename) keeps the key.
  first, second = _SOURCE.split("def shift(x):")
  assert fp({"descriptor/a.py": first, "b.py": "def shift(x):" + second}) == before
  # A changed statement, constant or default does not.
  assert fp({"a.py": _SOURCE.replace("x + 1", "x + 2")}) != before
  assert fp({"a.py": _SOURCE.replace("factor: float = 2.0", "factor: float = 3.0")}) != before
  assert fp({"a.py": _SOURCE.replace("return x * factor", "return x / factor")}) != before
  monkeypatch.undo()
  descriptor_cache.code_fingerprint.cache_clear()
  assert descriptor_cache.code_fingerprint("spinnet") != descriptor_cache.code_fingerprint("fpfh")


# The key the six-scene benchmark's descriptions were made under (b4dd1cf, 71dbc7a).
_SPINNET_FINGERPRINT = "da3c82285c17febf"


def test_the_spinnet_key_is_pinned():
  """A change to the code that describes changes this key, so cached descriptions are described
  again. If this fails, the change either alters descriptors (update the pin and say so in the
  commit) or computes the same bits (add its fingerprint to `_SAME_RESULTS_AS`, with what was
  compared), so that a later run on the same machine reuses what an earlier one described."""
  descriptor_cache.code_fingerprint.cache_clear()
  assert descriptor_cache.code_fingerprint("spinnet") == _SPINNET_FINGERPRINT


def test_code_recorded_as_computing_the_same_results_keeps_the_earlier_key(tmp_path, monkeypatch):
  fp = lambda files: _fingerprint(tmp_path, monkeypatch, files)  # noqa: E731
  before = fp({"a.py": _SOURCE})
  changed = _SOURCE.replace("return x + 1", "return 1 + x")
  raw = fp({"a.py": changed})
  assert raw != before
  monkeypatch.setitem(descriptor_cache._SAME_RESULTS_AS, raw, before)  # pylint: disable=protected-access
  assert fp({"a.py": changed}) == before
  assert fp({"a.py": _SOURCE.replace("x + 1", "x + 2")}) != before  # other code: its own key


def test_a_larger_count_describes_only_the_new_keypoints(tmp_path):
  """Keypoints of one order (random:250 is the first 250 of random:1000): the entry grows."""
  describe = _Counting()
  backend = DescriptorBackend(identity="test:v1", describe=describe, name="test")
  cache = descriptor_cache.DescriptorCache(tmp_path)
  rng = np.random.default_rng(0)
  points, keypoints = rng.normal(size=(50, 3)), rng.normal(size=(1000, 3))
  small = cache.get_or_compute(backend, points, keypoints[:250], 3, order="random")
  assert describe.rows == [250]
  large = cache.get_or_compute(backend, points, keypoints, 3, order="random")
  assert describe.rows == [250, 750] and cache.extended == 1 and cache.described == 1000
  np.testing.assert_array_equal(large[:250], small)
  np.testing.assert_array_equal(large, describe(points, keypoints, 3))  # as if described at once
  # A smaller count is a prefix of the entry: no call at all.
  middle = cache.get_or_compute(backend, points, keypoints[:500], 3, order="random")
  assert describe.rows == [250, 750, 1000] and cache.hits == 1
  np.testing.assert_array_equal(middle, large[:500])
  assert len(list((tmp_path / "test").glob("*.npz"))) == 1  # one entry per cloud and order


def test_keypoints_that_are_not_the_entrys_prefix_are_described_anew(tmp_path, caplog):
  describe = _Counting()
  backend = DescriptorBackend(identity="test:v1", describe=describe, name="test")
  cache = descriptor_cache.DescriptorCache(tmp_path)
  rng = np.random.default_rng(0)
  points, keypoints = rng.normal(size=(50, 3)), rng.normal(size=(20, 3))
  cache.get_or_compute(backend, points, keypoints, 3, order="random")
  other = keypoints[::-1].copy()
  caplog.set_level(logging.WARNING, logger=descriptor_cache.__name__)
  got = cache.get_or_compute(backend, points, other[:10], 3, order="random")
  assert "are not the ones asked for" in caplog.text and describe.rows == [20, 10]
  np.testing.assert_array_equal(got, describe(points, other[:10], 3))
  # Without an order, keypoints are their own entry: exact reuse only.
  cache.get_or_compute(backend, points, keypoints[:10], 3)
  cache.get_or_compute(backend, points, keypoints[:12], 3)
  assert describe.rows[-2:] == [10, 12]


def test_concurrent_writers_of_one_entry(setup):
  """Two evaluations sharing a cache used to collide on a fixed temporary name."""
  cache, backend, _, args, first, path = setup
  errors = []

  def write():
    for _ in range(40):
      try:
        cache._write(path, first, args[1])  # pylint: disable=protected-access
      except Exception as e:  # pylint: disable=broad-except
        errors.append(e)

  threads = [threading.Thread(target=write) for _ in range(3)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert errors == []
  read = cache._read(path, len(args[1]))["descriptors"]  # pylint: disable=protected-access
  np.testing.assert_array_equal(read, first)
  assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary left


def test_float32_and_bfloat16_descriptors_never_share_an_entry(tmp_path, monkeypatch):
  import types  # pylint: disable=g-import-not-at-top
  from spinnet_jax.storage import backends  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top
  # The identity's parts other than the precision come from the model; a stand-in spares the
  # test building a network (tens of seconds of initialisation on a busy CPU).
  stand_in = types.SimpleNamespace(source="weights.pkl", preset=get_preset("3dmatch"))
  monkeypatch.setattr(model_lib, "load_pretrained", lambda model, preset=None: stand_in)
  monkeypatch.setattr(backends, "_weights_digest", lambda loaded: "d1g35t")
  full, half = (backends.spinnet_backend("3dmatch", precision=p)
                for p in ("float32", "bfloat16"))
  assert full.identity == "spinnet:weights.pkl|3dmatch|d1g35t|float32"
  assert half.identity == "spinnet:weights.pkl|3dmatch|d1g35t|bfloat16"
  assert full.label == "SpinNet (3dmatch)"  # what float32 results have always shown
  assert half.label == "SpinNet (3dmatch, bfloat16)"
  cache = descriptor_cache.DescriptorCache(tmp_path)
  args = (np.zeros((5, 3)), np.zeros((2, 3)), 0)
  assert cache.key(full, *args) != cache.key(half, *args)
  # A backend built by hand that keeps the identity but changes the precision is kept apart too.
  relabelled = DescriptorBackend(identity=full.identity, describe=full.describe,
                                 precision="bfloat16")
  assert cache.key(relabelled, *args) != cache.key(full, *args)
  with pytest.raises(ValueError, match="precision must be one of"):
    backends.spinnet_backend("3dmatch", precision="float16")


@pytest.mark.parametrize("change", ["jax_version", "jaxlib_version", "backend", "device_kind"])
def test_another_jax_or_device_misses_the_cache(setup, monkeypatch, change):
  """An upgrade or a move to another device recomputes instead of reusing the old entries."""
  import jax  # pylint: disable=g-import-not-at-top
  import jaxlib  # pylint: disable=g-import-not-at-top
  cache, backend, describe, args, _, _ = setup
  cache.get_or_compute(backend, *args)
  assert describe.calls == 1  # the entry is used as it is
  if change == "jax_version":
    monkeypatch.setattr(jax, "__version__", "0.0.1")
  elif change == "jaxlib_version":
    monkeypatch.setattr(jaxlib, "__version__", "0.0.1")
  elif change == "backend":
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  else:
    class _Device:
      device_kind = "NVIDIA H100 80GB HBM3"
    monkeypatch.setattr(jax, "devices", lambda *a: [_Device()])
  cache.get_or_compute(backend, *args)
  assert describe.calls == 2
  assert change.split("_")[0] in descriptor_cache.runtime_identity("test")
