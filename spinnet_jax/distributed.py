"""Several processes, one job: JAX's own distributed runtime, started by entry points only.

An entry point (train.py, evaluate.py, spinnet-describe) calls `initialize` once, before any JAX
computation, with what its flags say:

* `--coordinator_address HOST:PORT --num_processes N --process_id I` on every process (process 0
  runs the coordinator at that address);
* or nothing but `JAX_COORDINATOR_ADDRESS` (with `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`) in the
  environment;
* or `--distributed` alone, which leaves everything to JAX's cluster auto-detection (SLURM's
  `srun`, Open MPI's `mpirun`, Kubernetes, Cloud TPU).

Without any of them the run is one process and nothing is started. CPU collectives go through
gloo (TCP), so N one-device CPU processes behave as one job of N devices. Everything else here
reads `jax.process_index()` / `jax.process_count()` and works the same in one process, so the
library can use it; only `initialize` changes the process, which is why the library never calls
it.
"""

from __future__ import annotations

import argparse
import os
from typing import Optional, Sequence, TypeVar

from spinnet_jax.errors import InputError

T = TypeVar("T")

# The environment variables JAX's own `initialize` reads when its arguments are None.
_ENV = {"coordinator_address": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
        "process_id": "JAX_PROCESS_ID"}


_SHUTDOWN_TIMEOUT_S = 12 * 3600


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """The multi-process flags of an argparse entry point (absl ones: see train.py)."""
  group = parser.add_argument_group(
      "several processes (JAX's distributed runtime; docs/scaling.md)")
  group.add_argument("--coordinator_address", default=None, metavar="HOST:PORT",
                     help="address of process 0's coordinator, the same on every process "
                          "(default $JAX_COORDINATOR_ADDRESS)")
  group.add_argument("--num_processes", type=int, default=None,
                     help="how many processes take part (default $JAX_NUM_PROCESSES)")
  group.add_argument("--process_id", type=int, default=None,
                     help="this process's index, 0 .. N-1 (default $JAX_PROCESS_ID)")
  group.add_argument("--distributed", action="store_true",
                     help="leave the three above to JAX's cluster auto-detection (SLURM srun, "
                          "Open MPI mpirun, Kubernetes)")


def define_absl_flags():
  """Defines the same four flags for an absl entry point; returns its `initialize` call."""
  from absl import flags  # pylint: disable=g-import-not-at-top
  address = flags.DEFINE_string("coordinator_address", None,
                                "HOST:PORT of process 0's coordinator, the same on every process "
                                "(default $JAX_COORDINATOR_ADDRESS); docs/scaling.md.")
  count = flags.DEFINE_integer("num_processes", None,
                               "Processes in the job (default $JAX_NUM_PROCESSES).")
  index = flags.DEFINE_integer("process_id", None,
                               "This process's index, 0..N-1 (default $JAX_PROCESS_ID).")
  auto = flags.DEFINE_bool("distributed", False,
                           "Join a multi-process job found by JAX's cluster auto-detection "
                           "(SLURM srun, Open MPI mpirun, Kubernetes).")
  return lambda: initialize(address.value, count.value, index.value, auto=auto.value)


def _from_env(name: str, value):
  if value is not None:
    return value
  text = os.environ.get(_ENV[name])
  if text is None or name == "coordinator_address":
    return text
  try:
    return int(text)
  except ValueError:
    raise InputError(f"${_ENV[name]}={text!r}: expected a whole number.") from None


def requested(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
              process_id: Optional[int] = None, auto: bool = False) -> bool:
  """Whether these settings (or the environment) ask for a multi-process run."""
  return auto or any(_from_env(name, value) is not None for name, value in (
      ("coordinator_address", coordinator_address), ("num_processes", num_processes),
      ("process_id", process_id)))


def initialize(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, *, auto: bool = False,
               timeout_s: int = 300) -> bool:
  """Joins the job when asked to (see the module docstring); for entry points only.

  Returns True when this process is now one of several, False for a plain one-process run (in
  which case nothing was changed). Errors on settings that cannot work, before JAX waits on a
  coordinator that will never come: an explicit address needs both a count and an index.
  """
  coordinator_address = _from_env("coordinator_address", coordinator_address)
  num_processes = _from_env("num_processes", num_processes)
  process_id = _from_env("process_id", process_id)
  if not requested(coordinator_address, num_processes, process_id, auto):
    return False
  if not auto:
    missing = [flag for flag, value in (("--coordinator_address", coordinator_address),
                                        ("--num_processes", num_processes),
                                        ("--process_id", process_id)) if value is None]
    if missing:
      raise InputError(f"several processes need {', '.join(missing)} as well (or "
                       f"${', $'.join(_ENV.values())}); or pass --distributed alone on a SLURM, "
                       "Open MPI or Kubernetes cluster for JAX to detect them.")
    if num_processes < 1 or not 0 <= process_id < num_processes:
      raise InputError(f"--process_id {process_id} must be in 0..{num_processes - 1} "
                       f"(--num_processes {num_processes}).")
  import jax  # pylint: disable=g-import-not-at-top
  # CPU devices of different processes reach each other through gloo over TCP; the setting is
  # process-wide, which is why only an entry point may call this function.
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  # At exit every process waits for the others (JAX's shutdown barrier): in evaluate.py the
  # processes other than 0 wait there while process 0 matches, which can take hours; a process
  # that dies is still noticed within JAX's heartbeat timeout.
  jax.distributed.initialize(coordinator_address=coordinator_address,
                             num_processes=num_processes, process_id=process_id,
                             initialization_timeout=timeout_s,
                             shutdown_timeout_seconds=_SHUTDOWN_TIMEOUT_S)
  return True


def initialize_from_args(args: argparse.Namespace) -> bool:
  """`initialize` with the flags of `add_arguments`."""
  return initialize(args.coordinator_address, args.num_processes, args.process_id,
                    auto=args.distributed)


def process_share(items: Sequence[T]) -> list[T]:
  """This process's items: every N-th, starting at its index (all of them in one process).

  Round-robin rather than contiguous blocks, so that sorted inputs whose size grows along the
  list (scans, fragments of one scene) spread their cost evenly.
  """
  import jax  # pylint: disable=g-import-not-at-top
  return list(items[jax.process_index()::jax.process_count()])


def process_count() -> int:
  import jax  # pylint: disable=g-import-not-at-top
  return jax.process_count()


def is_main_process() -> bool:
  """True in process 0 (and in a one-process run): the one that writes shared summaries."""
  import jax  # pylint: disable=g-import-not-at-top
  return jax.process_index() == 0


def barrier(name: str, timeout_s: float = _SHUTDOWN_TIMEOUT_S) -> None:
  """Waits until every process got here (nothing in one process).

  A barrier of JAX's coordination service, not a collective: processes may arrive hours apart
  (one described a larger share), where a gloo collective gives up after 30 s. The service's
  client has no public name in jax 0.10; JAX's own array serialization reaches it the same way.
  """
  import jax  # pylint: disable=g-import-not-at-top
  if jax.process_count() == 1:
    return
  from jax._src import distributed as jax_distributed  # pylint: disable=g-import-not-at-top
  client = jax_distributed.global_state.client
  if client is None:
    raise RuntimeError("several JAX processes but no distributed client: start them with "
                       "spinnet_jax.distributed.initialize.")
  client.wait_at_barrier(name, timeout_in_ms=int(timeout_s * 1000))
