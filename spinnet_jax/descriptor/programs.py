"""The compiled network programs: one per network structure, preset, precision and device set.

`network_program` is the one place that jits the network: every `SpinNetModel` of the same
structure shares its program (the weights are an argument, not constants), and several local
devices each take a slice of the batch through `shard_map`, so the spatial transformer's
per-patch loop is split too.
"""

from __future__ import annotations

import flax.nnx as nnx
import jax
import numpy as np

from spinnet_jax.descriptor import compilation
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import presets as presets_lib
from spinnet_jax.descriptor import spatial_transformer


def batch_coordinates_descriptors(graphdef: nnx.GraphDef, params: nnx.State,
                                  offsets: jax.Array, keypoints: jax.Array,
                                  preset: presets_lib.Preset,
                                  precision: compilation.Precision = "float32") -> jax.Array:
  """Raw descriptors of a batch of centred patches, pure (the body of every network program)."""
  network = nnx.merge(graphdef, params)
  # Planar coordinates straight into the network: the point layer reads each coordinate plane of
  # the voxel gathers, so no (B, J, K, L, k_v, 3) volume is built on the way.
  return network.from_coordinates(
      *spatial_transformer.voxel_coordinates(offsets, keypoints, preset), precision=precision)


_PROGRAMS: dict = {}


def network_program(graphdef: nnx.GraphDef, preset: presets_lib.Preset,
                    precision: compilation.Precision = "float32") -> compilation.Program:
  """`(params, offsets, keypoints) -> raw descriptors`, compiled once per structure, preset and
  precision (each precision has its own XLA options, `compilation.compiler_options`).

  Several local devices each take a slice of the batch (`shard_map`, so that the spatial
  transformer's per-patch loop is split too rather than gathered onto every device).
  """
  network_lib.check_precision(precision)
  devices = tuple(jax.local_devices())
  key = (graphdef, preset, precision, devices)
  if key not in _PROGRAMS:
    def local(params, offsets, keypoints):
      return batch_coordinates_descriptors(graphdef, params, offsets, keypoints, preset,
                                           precision)

    fun = local
    if len(devices) > 1:
      mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
      spec = jax.sharding.PartitionSpec
      fun = jax.shard_map(local, mesh=mesh, in_specs=(spec(), spec("batch"), spec("batch")),
                          out_specs=spec("batch"))
    _PROGRAMS[key] = compilation.Program(
        fun, f"the SpinNet network ({preset.name} preset, {precision})", precision=precision)
  return _PROGRAMS[key]
