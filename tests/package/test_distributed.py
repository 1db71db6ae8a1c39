"""Several processes on one machine (127.0.0.1, one CPU device each) give one process's results.

The jobs run real entry points (train.py, spinnet-describe, evaluate.py) as child processes that
join through `jax.distributed` with gloo collectives; every job is bounded in time and killed
when it overruns (tests/multiprocess.py).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import jax
import numpy as np
import pytest

import multiprocess as mp
from spinnet_jax.descriptor import checkpoints
from spinnet_jax import distributed

# One multi-process job at a time across the test workers (tests/conftest.py says why).
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_multiprocess_job_at_a_time")]

_HUNG_S = mp.HUNG_S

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
