"""Describing and evaluating on several processes (127.0.0.1, one CPU device each) give one
process's files and results (the training job: tests/package/test_distributed.py; the two files'
jobs never run at once: tests/conftest.py, `one_multiprocess_job_at_a_time`)."""

from __future__ import annotations

import json
import math
import pathlib
import sys

import numpy as np
import pytest

import multiprocess as mp

_HUNG_S = mp.HUNG_S

# One multi-process job at a time across the test workers (tests/conftest.py says why).
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_multiprocess_job_at_a_time")]


def test_spinnet_describe_on_two_processes_writes_the_one_process_folder(tmp_path, weights_home):
  from helpers import surface_cloud  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(3)
  clouds = tmp_path / "clouds"
  clouds.mkdir()
  for i in range(3):
    np.save(clouds / f"scan_{i}.npy", surface_cloud(rng, 3000 + 500 * i, 1.0))
  args = ["-m", "spinnet_jax.cli.describe", str(clouds / "*.npy"), "--output_dir",
          str(tmp_path / "two"), "--keypoints", "random:8", "--seed", "5"]
  codes = mp.run_job(args, 2, tmp_path / "log", timeout_s=_HUNG_S, env=mp.child_env(
      SPINNET_JAX_HOME=str(weights_home)))
  log = mp.logs(tmp_path / "log")
  assert codes == [0, 0], log
  # Each process took its own share: 2 and 1 of the 3 clouds.
  assert "process 0 of 2: 2 described" in log and "process 1 of 2: 1 described" in log, log
  one = spinnet_jax.describe_files([clouds / "*.npy"], tmp_path / "one", keypoints="random:8",
                                   seed=5)
  assert len(one.written) == 3
  for path in one.written:
    a, b = (describe_many.read_descriptors(d / path.name) for d in (tmp_path / "one",
                                                                    tmp_path / "two"))
    assert a.keys() == b.keys()
    for k in a:
      np.testing.assert_array_equal(np.asarray(b[k]), np.asarray(a[k]), err_msg=k)


def _without_timing(path: pathlib.Path) -> dict:
  """A results JSON without its wall-clock figures: the run's "timing" and each pair's estimator
  seconds (`ransac_s`, `estimate_s`), which differ between any two runs."""
  result = json.loads(path.read_text())
  result.pop("timing")
  for row in result["pairs"]:
    row.pop("ransac_s", None)
    row.pop("estimate_s", None)
  return result


def _same(a, b) -> bool:
  """Equal JSON, floats to 1e-9 relative: open3d's ICP (behind each pair's verdict figures) sums
  over OpenMP threads, so its last bits depend on how many threads the process had."""
  if isinstance(a, float) or isinstance(b, float):
    return isinstance(a, (int, float)) and isinstance(b, (int, float)) and (
        a == b or (math.isnan(a) and math.isnan(b))
        or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12))
  if isinstance(a, dict) and isinstance(b, dict):
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
  if isinstance(a, list) and isinstance(b, list):
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
  return a == b


def test_evaluate_on_two_processes_gives_the_one_process_json(tmp_path, weights_home):
  # 24 keypoints a fragment, as test_evaluate_cli's default run: the check is that two processes
  # write the one-process JSON, whatever its recall (50 described twice as many patches, 100 four
  # times, for the same check).
  args = [str(mp.REPO / "evaluate.py"), "--num_keypoints", "24", "--max_pairs", "3",
          "--ransac_iterations", "2000"]
  env = mp.child_env(SPINNET_JAX_HOME=str(weights_home))
  # Process 1 describes its share and waits; process 0 describes its own, then matches with
  # every fragment a hit in the shared cache. The one-process reference runs beside them.
  two = mp.start(mp.job([*args, "--cache_dir", str(tmp_path / "cache_two"), "--output",
                         str(tmp_path / "two" / "results.json")], 2), env, tmp_path / "log_two")
  one = mp.start([[sys.executable, *args, "--cache_dir", str(tmp_path / "cache_one"),
                   "--output", str(tmp_path / "one" / "results.json")]], env, tmp_path / "log_one")
  assert mp.wait(two, _HUNG_S) == [0, 0], mp.logs(tmp_path / "log_two")
  assert mp.wait(one, _HUNG_S) == [0], mp.logs(tmp_path / "log_one")
  for name in ("results.json", "results_fpfh.json"):
    two_result = json.loads((tmp_path / "two" / name).read_text())
    assert two_result["timing"]["cached_fragments"] == 3  # all described before process 0 ran
    two_json, one_json = (_without_timing(tmp_path / d / name) for d in ("two", "one"))
    assert _same(two_json, one_json), f"{name}: the 2-process results differ from 1 process"
  assert not (tmp_path / "two" / "results.json").with_name("table.txt").exists()
  # Both processes wrote into the one cache: one entry per fragment and descriptor.
  assert len(list((tmp_path / "cache_two").rglob("*.npz"))) == 2 * 3
