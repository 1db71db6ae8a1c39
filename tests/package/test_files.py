"""spinnet_jax.files: the one writer every file of the package goes through."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from spinnet_jax import files


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
  target = tmp_path / "out.json"
  files.write_json(target, {"a": 1})
  with pytest.raises(RuntimeError, match="killed"):
    with files.atomic_write(target, text=True) as f:
      f.write('{"a": 2, "trunc')
      raise RuntimeError("killed mid-write")
  assert json.loads(target.read_text()) == {"a": 1}
  assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_the_target_appears_only_when_complete(tmp_path):
  target = tmp_path / "sub" / "x.npz"  # the folder is created
  with files.atomic_write(target) as f:
    np.savez(f, x=np.arange(3))
    assert not target.exists()  # still the temporary, beside it
    (temporary,) = target.parent.iterdir()
    assert temporary.name.startswith(".x.npz.") and temporary.name.endswith(".tmp")
  with np.load(target) as data:
    np.testing.assert_array_equal(data["x"], np.arange(3))
  assert files.sha256_of(target) == __import__("hashlib").sha256(target.read_bytes()).hexdigest()


def test_new_files_get_the_umask_mode_not_0600(tmp_path):
  old = os.umask(0o022)
  try:
    files.write_text(tmp_path / "t.txt", "hello")
    files.write_npy(tmp_path / "a.npy", np.zeros(2))
  finally:
    os.umask(old)
  for name in ("t.txt", "a.npy"):
    assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name
  assert (tmp_path / "t.txt").read_text() == "hello"
