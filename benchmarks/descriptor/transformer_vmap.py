"""The voxel query under `jax.vmap`: pruning kept (this package) against a plain `lax.switch`.

A batched `lax.switch` becomes a select that runs every candidate-list size; the package's batching
rule runs one size per block for the whole batch. Both are compiled in this process (YNNPACK
fusions off, as `describe` compiles) and timed interleaved, best of `--repeats`, on the 3dmatch
golden patches; the results are checked to be identical. Prints patches/s and the load average.

Run:  python benchmarks/descriptor/transformer_vmap.py [--batch 8] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks" / "descriptor"))  # describe.py


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args()
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from describe import OPTIONS, _patches, best_times  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      spatial_transformer as st)
  from spinnet_jax.descriptor import voxel_query
  from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top

  preset = get_preset("3dmatch")
  patches = jnp.asarray(_patches(args.batch))
  keypoints = patches[:, -1]
  aligned = jax.jit(jax.vmap(lambda o, k: st.aligned_patch(o, k, True)))(
      patches - keypoints[:, None], keypoints)
  kept = voxel_query._switch_keeping_pruning  # pylint: disable=protected-access
  compiled = {}
  for name, switch in (("pruning kept", kept),
                       ("plain lax.switch", lambda i, b, *o: jax.lax.switch(i, b, *o))):
    voxel_query._switch_keeping_pruning = switch  # pylint: disable=protected-access
    fn = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query_pruned(a, preset)),
                 compiler_options=OPTIONS["ynn_off"])
    compiled[name] = fn.lower(aligned).compile()
  voxel_query._switch_keeping_pruning = kept  # pylint: disable=protected-access
  results = {name: c(aligned) for name, c in compiled.items()}
  for a, b in zip(*results.values()):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  times = best_times({name: (lambda c=c: jax.block_until_ready(c(aligned)))
                      for name, c in compiled.items()}, args.repeats)
  for name, t in times.items():
    print(f"voxel query under jax.vmap, batch {args.batch}, {name}: {args.batch / t:.1f} patches/s")
  print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
  main()
