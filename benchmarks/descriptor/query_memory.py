"""Memory per patch of both voxel-query paths, from XLA's memory_analysis (compiles, runs nothing).

`jax.vmap` of `voxel_query_dense` (the GPU path) and of `voxel_query_pruned` (the CPU path) over
batches of 2 and 4 patches of 2048 points (3dmatch grid), compiled for this machine's backend;
the per-patch figure is half the growth of temporaries + arguments + outputs from 2 to 4.

Run:  python benchmarks/descriptor/query_memory.py
"""

from __future__ import annotations

import functools
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))


def main() -> None:
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      presets, spatial_transformer)
  from spinnet_jax.descriptor import voxel_query
  preset = presets.get_preset("3dmatch")
  for name, query in (("dense (GPU path)", voxel_query.voxel_query_dense),
                      ("pruned (CPU path)", voxel_query.voxel_query_pruned)):
    total = {}
    for batch in (2, 4):
      fn = jax.jit(jax.vmap(functools.partial(query, preset=preset, index_dtype=jnp.int16)))
      stats = fn.lower(jax.ShapeDtypeStruct((batch, 2048, 3), jnp.float32)).compile()
      stats = stats.memory_analysis()
      total[batch] = (stats.temp_size_in_bytes + stats.argument_size_in_bytes +
                      stats.output_size_in_bytes)
    print(f"{name}: {(total[4] - total[2]) / 2 / 2**20:.1f} MiB per patch; "
          f"{total[4] / 2**20:.1f} MiB at batch 4 ({jax.default_backend()})")


if __name__ == "__main__":
  main()
