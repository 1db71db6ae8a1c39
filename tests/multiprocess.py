"""Starts local multi-process JAX jobs for tests: 127.0.0.1 only, a free port, bounded in time.

Every process gets one CPU device and one XLA thread pool of its own; a job that does not end
within its timeout is killed (all of its processes), so a hung collective fails the test instead
of hanging CI.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time
from typing import Sequence

REPO = pathlib.Path(__file__).resolve().parent.parent

# A job still running after this long is taken as hung and killed. The jobs of the multi-process
# tests take well under it; on this 2-core machine at load average 10-15 (other jobs beside the
# suite) the slowest took about 3 minutes.
HUNG_S = 420


def free_port() -> int:
  with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def child_env(devices: int = 1, **extra: str) -> dict[str, str]:
  """The test's environment for a child: this checkout first, `devices` CPU devices."""
  # tests/ for the helpers, tests/training/ for test_training's tiny data set and configs (as
  # pyproject.toml's pytest `pythonpath` gives this process).
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([
      str(REPO), str(REPO / "tests"), str(REPO / "tests" / "training"),
      os.environ.get("PYTHONPATH", "")]),
             JAX_PLATFORMS="cpu")
  flags = [f for f in env.get("XLA_FLAGS", "").split()
           if not f.startswith("--xla_force_host_platform_device_count")]
  if devices > 1:
    flags.append(f"--xla_force_host_platform_device_count={devices}")
  env["XLA_FLAGS"] = " ".join(flags)
  for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    env.pop(name, None)
  env.update(extra)
  return env


def start(commands: Sequence[Sequence[str]], env: dict[str, str], log_dir: pathlib.Path
          ) -> list[subprocess.Popen]:
  """Starts each command in its own process group, output into log_dir/<i>.log."""
  log_dir.mkdir(parents=True, exist_ok=True)
  procs = []
  for i, command in enumerate(commands):
    log = open(log_dir / f"{i}.log", "w")  # pylint: disable=consider-using-with
    procs.append(subprocess.Popen(list(command), env=env, stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True, cwd=REPO))
    log.close()
  return procs


def kill(procs: Sequence[subprocess.Popen]) -> None:
  """SIGKILL to each process group we started (the process and anything it spawned)."""
  for p in procs:
    if p.poll() is None:
      with contextlib.suppress(ProcessLookupError):
        os.killpg(p.pid, signal.SIGKILL)
  for p in procs:
    p.wait()


def wait(procs: Sequence[subprocess.Popen], timeout_s: float) -> list[int]:
  """Return codes of all; on timeout every process is killed and the test fails with -9s."""
  deadline = time.monotonic() + timeout_s
  try:
    while any(p.poll() is None for p in procs):
      if time.monotonic() > deadline:
        break
      # One failed process leaves the other waiting on a collective: stop them all.
      if any(p.poll() not in (None, 0) for p in procs):
        time.sleep(2)
        break
      time.sleep(0.2)
  finally:
    kill(procs)
  return [p.returncode for p in procs]


def logs(log_dir: pathlib.Path, tail: int = 3000) -> str:
  return "\n".join(f"--- {p.name}\n{p.read_text()[-tail:]}" for p in sorted(log_dir.glob("*.log")))


def job(argv: Sequence[str], num_processes: int) -> list[list[str]]:
  """`python argv... --coordinator_address 127.0.0.1:PORT --num_processes N --process_id I`."""
  address = f"127.0.0.1:{free_port()}"
  return [[sys.executable, *argv, "--coordinator_address", address,
           "--num_processes", str(num_processes), "--process_id", str(i)]
          for i in range(num_processes)]


def run_job(argv: Sequence[str], num_processes: int, log_dir: pathlib.Path,
            timeout_s: float = 150, env: dict[str, str] | None = None) -> list[int]:
  """Runs `job(argv, num_processes)` to its end (or kills it at `timeout_s`)."""
  return wait(start(job(argv, num_processes), env or child_env(), log_dir), timeout_s)
