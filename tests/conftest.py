"""Shared fixtures: the one way tests reach ../shared (goldens, weights, data) and PRNG keys."""

from __future__ import annotations

import os
import pathlib
import shutil

import jax
import numpy as np
import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def _shared_dir() -> pathlib.Path:
  return pathlib.Path(os.environ.get("SPINNET_JAX_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> pathlib.Path:
  """The project's ../shared folder (goldens, weights, data); skips where it is absent."""
  path = _shared_dir()
  if not (path / "golden").is_dir():
    if os.environ.get("CI"):
      pytest.fail(f"CI run without the shared fixtures at {path}: parity tests must run in CI.")
    pytest.skip(f"the reference fixtures (goldens, official weights, real fragments) are not at "
                f"{path}: they come with the development checkout only; set SPINNET_JAX_SHARED "
                "to their folder to run these tests.")
  return path


@pytest.fixture(scope="session")
def weights_home(shared_dir, tmp_path_factory) -> pathlib.Path:
  """A SPINNET_JAX_HOME cache holding copies of the official checkpoints (no network)."""
  home = tmp_path_factory.mktemp("spinnet_jax_home")
  for name in ("3DMatch_best.pkl", "KITTI_best.pkl"):
    shutil.copy(shared_dir / "weights" / name, home / name)
  old = os.environ.get("SPINNET_JAX_HOME")
  os.environ["SPINNET_JAX_HOME"] = str(home)
  yield home
  if old is None:
    os.environ.pop("SPINNET_JAX_HOME", None)
  else:
    os.environ["SPINNET_JAX_HOME"] = old


@pytest.fixture(scope="session")
def golden(shared_dir):
  """Loader for the golden files: golden('3dmatch'|'eth'|'kitti') -> dict of numpy arrays."""
  cache = {}

  def load(name: str) -> dict:
    if name not in cache:
      with np.load(shared_dir / "golden" / f"spinnet_{name}_golden.npz") as f:
        cache[name] = {k: f[k] for k in f.files}
    return cache[name]

  return load


@pytest.fixture
def keys():
  """Hands out fresh, deterministic PRNG keys: keys() -> key."""
  base = jax.random.key(20210601)
  counter = iter(range(1_000_000))
  return lambda: jax.random.fold_in(base, next(counter))


def pytest_terminal_summary(terminalreporter):
  """Skips grouped by reason, one line each (pytest's -rs repeats a reason for every test)."""
  reasons = {}
  for report in terminalreporter.stats.get("skipped", []):
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    reason = reason.removeprefix("Skipped: ")
    reasons[reason] = reasons.get(reason, 0) + 1
  if reasons:
    terminalreporter.section("skipped tests, by reason")
    for reason, count in reasons.items():
      terminalreporter.line(f"{count} skipped: {reason}")
