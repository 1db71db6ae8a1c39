"""Shared fixtures: the one way tests reach ../shared (goldens, weights, data) and PRNG keys.

The session also gets a SPINNET_JAX_HOME of its own (a temporary folder; the user's
~/.cache/spinnet_jax is never read or written) holding a persistent XLA compilation cache that
this process and every child it starts share: evaluate.py, spinnet-register and train.py switch
the cache on there themselves, and `python -c` children and this process read it from
JAX_COMPILATION_CACHE_DIR. A program that takes seconds to compile (the network, SpinNet's random
initialisers: ~40 of them, each seconds long, in every process that builds a SpinNet) is then
compiled once per test session instead of once per process.
"""

from __future__ import annotations

import fcntl
import os
import pathlib
import shutil
import tempfile

import jax
import numpy as np
import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
# The entry points' threshold (compilation.enable_persistent_cache): only programs worth a file.
_MIN_COMPILE_SECS = "0.5"
_SESSION_ENV = ("SPINNET_JAX_HOME", "JAX_COMPILATION_CACHE_DIR",
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
# Names the session's home to pytest-xdist workers (where xdist is used).
_HOME_MARK = "SPINNET_JAX_TEST_SESSION_HOME"
# The user's own SPINNET_JAX_HOME (or ~/.cache/spinnet_jax) before the session replaced it: where
# `released_weights` looks for the official checkpoints outside the development checkout.
_USER_HOME_MARK = "SPINNET_JAX_TEST_USER_HOME"
_saved_env: dict = {}
_session_home: list = []


def pytest_configure(config):
  """Points SPINNET_JAX_HOME and the compilation cache at a fresh folder before any compile.

  JAX decides once per process, at its first compile, whether a cache is used; collection already
  compiles, so this cannot wait for a fixture.
  """
  del config
  if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get(_HOME_MARK):
    # A pytest-xdist worker: use the controller's home (and cache), inherited with its
    # environment, so that the workers share compiled programs too.
    home = pathlib.Path(os.environ[_HOME_MARK])
    jax.config.update("jax_compilation_cache_dir", str(home / "xla_cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(_MIN_COMPILE_SECS))
    _session_home.append(home)
    return
  home = pathlib.Path(tempfile.mkdtemp(prefix="spinnet_jax_test_home_"))
  _session_home.append(home)
  _saved_env.update({name: os.environ.get(name)
                     for name in _SESSION_ENV + (_HOME_MARK, _USER_HOME_MARK)})
  os.environ[_USER_HOME_MARK] = os.environ.get(
      "SPINNET_JAX_HOME", os.path.expanduser(os.path.join("~", ".cache", "spinnet_jax")))
  os.environ[_HOME_MARK] = str(home)
  os.environ.update(SPINNET_JAX_HOME=str(home), JAX_COMPILATION_CACHE_DIR=str(home / "xla_cache"),
                    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=_MIN_COMPILE_SECS)
  jax.config.update("jax_compilation_cache_dir", str(home / "xla_cache"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", float(_MIN_COMPILE_SECS))


def pytest_unconfigure(config):
  del config
  if not _saved_env:  # a worker: the controller cleans up
    return
  for name, value in _saved_env.items():
    if value is None:
      os.environ.pop(name, None)
    else:
      os.environ[name] = value
  for home in _session_home:
    shutil.rmtree(home, ignore_errors=True)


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
def weights_home(shared_dir) -> pathlib.Path:
  """The session's SPINNET_JAX_HOME, now holding copies of the official checkpoints (no network).

  Children started with this home (the default: they inherit the environment) share the session's
  compilation cache.
  """
  home = _session_home[-1]
  for name in ("3DMatch_best.pkl", "KITTI_best.pkl"):
    if not (home / name).exists():
      # Copied under a name of this process's own, then renamed: a parallel worker sees either
      # no file or the whole one.
      copying = home / f".{name}.{os.getpid()}.copying"
      shutil.copy(shared_dir / "weights" / name, copying)
      os.replace(copying, home / name)
  return home


@pytest.fixture(scope="session")
def released_weights() -> pathlib.Path:
  """The session's SPINNET_JAX_HOME holding the official checkpoints, with or without ../shared.

  From ../shared/weights in the development checkout; elsewhere from the user's own
  SPINNET_JAX_HOME (or ~/.cache/spinnet_jax) where a `python -m spinnet_jax.selfcheck` or any
  first use downloaded them. Skips when neither has them (the tests never download).
  """
  home = _session_home[-1]
  sources = [_shared_dir() / "weights",
             pathlib.Path(os.environ.get(_USER_HOME_MARK, "/nonexistent"))]
  for name in ("3DMatch_best.pkl", "KITTI_best.pkl"):
    if (home / name).exists():
      continue
    found = [d / name for d in sources if (d / name).is_file()]
    if not found:
      pytest.skip(f"the official {name} is neither in {sources[0]} nor in {sources[1]}; "
                  "run `python -m spinnet_jax.selfcheck` once (it downloads them) or set "
                  "SPINNET_JAX_HOME to a folder that holds them.")
    copying = home / f".{name}.{os.getpid()}.copying"
    shutil.copy(found[0], copying)
    os.replace(copying, home / name)
  return home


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
def one_multiprocess_job_at_a_time():
  """Holds a lock shared by the session's test workers while a test runs its multi-process job.

  Two such jobs at once (five JAX processes beside the other worker, on 2 cores) slowed one
  process enough for its partner's gloo rendezvous to give up after its fixed 30 s (a CI run of
  2026-12-23 failed so); one at a time, each gets the cores the test was written for.
  """
  with open(_session_home[-1] / "multiprocess.lock", "w") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
    yield


@pytest.fixture
def keys():
  """Hands out fresh, deterministic PRNG keys: keys() -> key."""
  base = jax.random.key(20210601)
  counter = iter(range(1_000_000))
  return lambda: jax.random.fold_in(base, next(counter))


def pytest_collection_modifyitems(config, items):
  """Test files holding a `slow` test run first, the others after, each file whole and in order.

  With `--no-loadscope-reorder` (pyproject.toml) the two workers take files in this order, so
  they start on the long files and finish on short ones. xdist's own order (most tests first)
  left the gradient checks, long files of few tests, to the end: one worker ran them alone for
  minutes while the other had nothing left.
  """
  del config
  slow = {item.path for item in items if item.get_closest_marker("slow")}
  items.sort(key=lambda item: item.path not in slow)  # a stable sort keeps each file together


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
