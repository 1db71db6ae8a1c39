"""The accelerator batch rule (fake memory statistics in, batch out) and GPU lowering on a CPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import random_model, small_preset
from spinnet_jax.descriptor import device_memory
from spinnet_jax.descriptor import programs
from spinnet_jax.descriptor import spatial_transformer
from spinnet_jax.descriptor import voxel_query
from spinnet_jax.descriptor.presets import get_preset

GiB, MiB = 2**30, 2**20


class FakeDevice:
  def __init__(self, stats):
    self.stats = stats

  def memory_stats(self):
    if isinstance(self.stats, Exception):
      raise self.stats
    return self.stats


@pytest.mark.parametrize("stats, free", [
    ({"bytes_limit": 16 * GiB, "bytes_in_use": 2 * GiB}, 14 * GiB),
    ({"bytes_in_use": 5}, None),  # no limit reported
    (None, None),                 # the CPU backend
    (NotImplementedError("memory_stats"), None),
])
def test_free_bytes_from_memory_stats(stats, free):
  assert device_memory.free_bytes(FakeDevice(stats)) == free


def test_a_16gb_card_never_gets_the_program_that_needs_15gb():
  # 239 MiB a patch: the dense query before its voxel loop (at the old default batch of 64, 15 GB).
  old_dense = device_memory.ProgramCost(fixed=300 * MiB, per_patch=239 * MiB)
  free = device_memory.free_bytes(FakeDevice({"bytes_limit": 16 * GiB, "bytes_in_use": 0}))
  batch = device_memory.batch_for_memory(old_dense, free)
  assert batch == 32  # 64 would need 15.2 GiB
  assert old_dense.bytes_at(batch) <= device_memory.MEMORY_FRACTION * 16 * GiB
  assert device_memory.batch_for_memory(old_dense, 80 * GiB) == 128
  # Unknown memory: the documented default (8 GiB free), so 16 patches.
  assert device_memory.batch_for_memory(old_dense, None) == 16
  # Two local devices: a batch per device, twice over.
  assert device_memory.batch_for_memory(old_dense, free, num_devices=2) == 64
  # 20 MiB a patch (the blocked dense query) reaches the cap on a 16 GB card.
  blocked = device_memory.ProgramCost(fixed=300 * MiB, per_patch=20 * MiB)
  assert device_memory.batch_for_memory(blocked, free) == device_memory.MAX_BATCH_PER_DEVICE


def test_too_little_memory_runs_one_patch_with_a_warning(caplog):
  cost = device_memory.ProgramCost(fixed=0, per_patch=3 * GiB)
  assert device_memory.batch_for_memory(cost, 2 * GiB) == 1
  assert "One patch per device needs 3.00 GiB" in caplog.text


def test_measured_cost_predicts_a_larger_batch():
  """memory_analysis of the CPU network program: linear in the batch, as the rule assumes."""
  model = random_model(small_preset(points_per_patch=128, elevation_rings=10))
  program = programs.network_program(model.graphdef, model.preset)
  params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), model.params)
  n = model.preset.points_per_patch

  def compile_at(b):
    return program.compile(params, jax.ShapeDtypeStruct((b, n, 3), jnp.float32),
                           jax.ShapeDtypeStruct((b, 3), jnp.float32))

  cost = device_memory.measure_cost(compile_at)
  assert cost.per_patch > 0
  measured = device_memory._total_bytes(compile_at(8))  # pylint: disable=protected-access
  assert abs(cost.bytes_at(8) - measured) <= 0.1 * measured, (cost, measured)


def test_the_dense_query_keeps_its_temporaries_per_patch_small():
  preset = get_preset("3dmatch")
  query = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query_dense(a, preset, jnp.int16)))
  temps = [query.lower(jax.ShapeDtypeStruct((b, preset.points_per_patch, 3), jnp.float32))
           .compile().memory_analysis().temp_size_in_bytes for b in (1, 2)]
  assert temps[1] - temps[0] < 32 * MiB, temps  # was 239 MiB before the voxel blocks


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_the_describe_program_lowers_for_cuda_on_a_cpu(precision):
  """The GPU program (dense query, vmapped patches) lowers without a GPU: no CPU-only op."""
  model = random_model(small_preset(elevation_rings=10, points_per_patch=256))
  params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), model.params)
  fun = jax.jit(lambda p, o, k: programs.batch_coordinates_descriptors(
      model.graphdef, p, o, k, model.preset, precision))
  args = (params, jax.ShapeDtypeStruct((4, 256, 3), jnp.float32),
          jax.ShapeDtypeStruct((4, 3), jnp.float32))
  cuda = fun.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
  cpu = fun.trace(*args).lower().as_text()
  assert "tensor<4x32xf32>" in cuda.split("func.func public @main")[1].split("{")[0]
  # Different programs: the GPU one takes the dense query and the batch at once (vmap).
  assert cuda != cpu
