"""A SpinNet with fresh random weights, built fast: for training from scratch and for tests.

Kept out of network.py on purpose: the descriptor cache fingerprints the modules that decide a
description (`storage.descriptor_cache`), and random initialisation decides none (described
networks carry weights that were loaded or trained).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from spinnet_jax.descriptor.network import SpinNet, unfilled_spinnet


@functools.cache
def _initialise():
  """One program for every initialiser, compiled once a process for all seeds.

  XLA:CPU's default backend optimisation spends about 0.3-0.9 s on each threefry initialiser
  (12 s for the network, whether op by op or in one program, measured on the 2-core EPYC);
  level 1 compiles the whole program in about 3 s and gives the same bits as building the
  network eagerly (tests/descriptor/test_model.py); level 0 moved biases by one ulp.
  """
  return jax.jit(lambda seed: nnx.state(SpinNet(rngs=nnx.Rngs(jax.random.key(seed)))),
                 compiler_options={"xla_backend_optimization_level": 1})


@functools.cache
def _graphdef():
  """SpinNet's structure (immutable: every network `random_spinnet` builds shares it)."""
  return nnx.graphdef(unfilled_spinnet())


def random_spinnet(seed: int) -> SpinNet:
  """`SpinNet(rngs=nnx.Rngs(seed))`, the same values, without its slow eager start-up."""
  return nnx.merge(_graphdef(), _initialise()(jnp.asarray(seed, jnp.int32)))
