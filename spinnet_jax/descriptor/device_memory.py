"""The accelerator batch size: as many patches per network call as the device's memory allows.

A fixed default cannot fit every card: the describe program's temporaries grow linearly with the
batch, so the rule measures them. XLA's `compiled.memory_analysis()` of the network program at
two small batch sizes gives a fixed cost and a cost per patch (temporaries, arguments and
outputs, per device); the device's free memory (`device.memory_stats()`: `bytes_limit -
bytes_in_use`, where the backend reports it) times `MEMORY_FRACTION` then bounds the batch.
A device that reports no statistics is assumed to have `DEFAULT_FREE_BYTES` free (8 GiB, the
smallest card this package expects to run on). The batch is a power of two per device (few
compiled shapes), at least 1 and at most `MAX_BATCH_PER_DEVICE`. CPUs keep the measured
default of `api.DEFAULT_CPU_BATCH` (larger batches are not faster there).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable, Optional, Sequence

logger = logging.getLogger(__name__)

DEFAULT_FREE_BYTES = 8 * 2**30
# The rest stays for the arrays around the program (the cloud, the next batch's patches, other
# programs' buffers) and for XLA's allocator fragmentation.
MEMORY_FRACTION = 0.6
MAX_BATCH_PER_DEVICE = 256


@dataclasses.dataclass(frozen=True)
class ProgramCost:
  """Bytes a compiled program needs per device: `fixed + per_patch * batch_per_device`."""
  fixed: int
  per_patch: int

  def bytes_at(self, batch_per_device: int) -> int:
    return self.fixed + self.per_patch * batch_per_device


def _total_bytes(compiled) -> int:
  m = compiled.memory_analysis()
  if m is None:
    raise ValueError("this backend gives no memory analysis of compiled programs")
  return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes
          - m.alias_size_in_bytes)


def measure_cost(compile_at: Callable[[int], object], batches: Sequence[int] = (2, 4)
                 ) -> ProgramCost:
  """Fixed and per-patch bytes from the programs `compile_at(batch_per_device)` returns."""
  small, large = batches
  low, high = _total_bytes(compile_at(small)), _total_bytes(compile_at(large))
  per_patch = max(1, -(-(high - low) // (large - small)))
  return ProgramCost(fixed=max(0, low - per_patch * small), per_patch=per_patch)


def free_bytes(device) -> Optional[int]:
  """`bytes_limit - bytes_in_use` of `device`, or None where the backend does not say."""
  try:
    stats = device.memory_stats()
  except Exception:  # pylint: disable=broad-except  (backends raise various "unimplemented")
    return None
  if not stats or "bytes_limit" not in stats:
    return None
  return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def batch_for_memory(cost: ProgramCost, free: Optional[int], num_devices: int = 1) -> int:
  """The batch (all local devices together) whose program fits `MEMORY_FRACTION` of `free`."""
  budget = MEMORY_FRACTION * (DEFAULT_FREE_BYTES if free is None else free)
  per_device = 1
  while (per_device * 2 <= MAX_BATCH_PER_DEVICE
         and cost.bytes_at(per_device * 2) <= budget):
    per_device *= 2
  if cost.bytes_at(per_device) > budget:
    logger.warning("One patch per device needs %.2f GiB, more than %.0f%% of the %.2f GiB free; "
                   "running one at a time anyway.", cost.bytes_at(1) / 2**30,
                   100 * MEMORY_FRACTION, budget / MEMORY_FRACTION / 2**30)
  return per_device * num_devices


_CHOSEN: dict = {}


def network_batch_size(model, precision: str = "float32") -> int:
  """The accelerator batch of `model`'s network program on the local devices (cached)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import programs  # pylint: disable=g-import-not-at-top
  devices = tuple(jax.local_devices())
  key = (model.graphdef, model.preset, precision, devices)
  if key not in _CHOSEN:
    program = programs.network_program(model.graphdef, model.preset, precision)
    n = model.preset.points_per_patch
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), model.params)

    def compile_at(per_device: int):
      b = per_device * len(devices)
      return program.compile(params, jax.ShapeDtypeStruct((b, n, 3), jnp.float32),
                             jax.ShapeDtypeStruct((b, 3), jnp.float32))

    cost = measure_cost(compile_at)
    free = [free_bytes(d) for d in devices]
    least = None if any(f is None for f in free) else min(free)
    _CHOSEN[key] = batch_for_memory(cost, least, len(devices))
    logger.info("Batch of %d patches on %d %s device(s): %.1f MiB per patch, %.1f MiB fixed, "
                "%s free per device.", _CHOSEN[key], len(devices), devices[0].platform,
                cost.per_patch / 2**20, cost.fixed / 2**20,
                f"{least / 2**30:.1f} GiB" if least is not None else
                f"unknown (assumed {DEFAULT_FREE_BYTES / 2**30:.0f} GiB)")
  return _CHOSEN[key]
