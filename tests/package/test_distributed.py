"""Several processes on one machine (127.0.0.1, one CPU device each) give one process's results.

The jobs run real entry points (train.py, spinnet-describe, evaluate.py) as child processes that
join through `jax.distributed` with gloo collectives; every job is bounded in time and killed
when it overruns (tests/multiprocess.py).
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time

import jax
import numpy as np
import pytest

import multiprocess as mp
from spinnet_jax.descriptor import checkpoints
from spinnet_jax import distributed

pytestmark = pytest.mark.slow

# A job still running after this long is taken as hung and killed. The jobs here take well under
# it; on this 2-core machine at load average 10-15 (other jobs beside the suite) the slowest took
# about 3 minutes.
_HUNG_S = 420

_TRAIN_CONFIG = """
from test_training import tiny_config
def get_config():
  # Adam with eps = 1 turns the update into a smooth function of the gradient (see
  # test_training's 1-vs-2-device test), so parameters compare gradients, not sign noise.
  return tiny_config({root!r}, {cache!r}, **{{"optim.eps": 1.0, "optim.learning_rate": 0.1,
                                              "optim.weight_decay": 0.0,
                                              "num_train_steps": 8}})
"""


def test_flags_need_all_three_and_nothing_starts_without_them(monkeypatch):
  for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    monkeypatch.delenv(name, raising=False)
  assert not distributed.requested()
  assert distributed.initialize() is False  # a plain run: nothing started
  with pytest.raises(ValueError, match="--num_processes, --process_id"):
    distributed.initialize("127.0.0.1:1234")
  with pytest.raises(ValueError, match=r"--process_id 2 must be in 0\.\.1"):
    distributed.initialize("127.0.0.1:1234", 2, 2)
  monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
  with pytest.raises(ValueError, match=r"\$JAX_NUM_PROCESSES='two'"):
    distributed.initialize()
  assert distributed.process_share(list(range(5))) == list(range(5))


def _network_variables(step_dir: pathlib.Path) -> dict:
  network, _, _ = checkpoints.restore_network(step_dir)
  return jax.device_get(checkpoints.network_variables(network))


@pytest.fixture(scope="module")
def train_config(tmp_path_factory) -> pathlib.Path:
  from test_training import write_tiny_dataset  # pylint: disable=g-import-not-at-top
  root = write_tiny_dataset(tmp_path_factory.mktemp("fragments"))
  config = root / "config_tiny.py"
  config.write_text(_TRAIN_CONFIG.format(root=str(root), cache=str(root / "cache")))
  return config


def test_two_processes_train_as_one_process_of_two_devices_and_resume_after_a_kill(
    train_config, tmp_path):
  train = [str(mp.REPO / "train.py"), "--config", str(train_config)]
  # The reference: one process, two CPU devices, the same global batch of 4, uninterrupted.
  # It runs beside the first two-process job (most of both is single-threaded compiling).
  reference = mp.start([[sys.executable, *train, "--workdir", str(tmp_path / "one")]],
                       mp.child_env(devices=2), tmp_path / "log_one")

  # Two processes of one device each, killed (SIGKILL, both) once step 2 is saved.
  two = tmp_path / "two"
  job = mp.job([*train, "--workdir", str(two)], 2)
  procs = mp.start(job, mp.child_env(), tmp_path / "log_killed")
  deadline = time.monotonic() + _HUNG_S
  saved = two / checkpoints.CHECKPOINT_SUBDIR / "2" / "checksums.json"
  while not saved.exists() and time.monotonic() < deadline and all(
      p.poll() is None for p in procs):
    time.sleep(0.1)
  mp.kill(procs)
  assert saved.exists(), mp.logs(tmp_path / "log_killed")
  steps = sorted(int(p.name) for p in (two / checkpoints.CHECKPOINT_SUBDIR).iterdir()
                 if p.name.isdigit())
  assert steps[-1] < 8, f"the job finished before the kill ({steps}): nothing to resume"

  assert mp.wait(reference, _HUNG_S) == [0], mp.logs(tmp_path / "log_one")

  # The same command again resumes on both processes and finishes the run.
  codes = mp.wait(mp.start(job, mp.child_env(), tmp_path / "log_resumed"), _HUNG_S)
  log = mp.logs(tmp_path / "log_resumed", tail=100_000)
  assert codes == [0, 0], log
  assert log.count("Resuming from step") == 2, log  # each process restored, from Orbax

  one = _network_variables(tmp_path / "one" / checkpoints.CHECKPOINT_SUBDIR / "8")
  both = _network_variables(two / checkpoints.CHECKPOINT_SUBDIR / "8")
  # Measured: equal to the last bit (the same partitioned program; only the all-reduce moved
  # from in-process to gloo). The bound leaves room for another reduction order.
  for path, a in jax.tree_util.tree_flatten_with_path(one)[0]:
    b = both
    for key in path:
      b = b[key.key]
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-5 * max(np.abs(a).max(), 1e-3),
                               err_msg=jax.tree_util.keystr(path))
  # One metrics log, written by process 0: each logged step once, even across the resume.
  steps_logged = [json.loads(line)["step"] for line in
                  (two / "metrics.jsonl").read_text().splitlines()]
  assert sorted(set(steps_logged)) == list(range(1, 9)), steps_logged
  reference_log = (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()
  assert len(steps_logged) == len(reference_log), (steps_logged, len(reference_log))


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
  args = [str(mp.REPO / "evaluate.py"), "--num_keypoints", "100", "--max_pairs", "3",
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
