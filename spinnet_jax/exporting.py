"""The describe program as a serialisable `jax.export.Exported`, to run with nothing but jax.

  exported = spinnet_jax.export("3dmatch", num_points=20000, num_keypoints=1000)
  blob = exported.serialize()                      # bytes: write them anywhere
  # ... later, elsewhere, with only jax installed:
  descriptors = jax.export.deserialize(blob).call(points, keypoints, jax.random.key(0))

The program is `make_describe_fn`'s (the pure float32 path: the patch sampling from the key, the
spatial transformer, the network), lowered once for fixed shapes and for each platform asked
for; a CPU-only machine can lower it for CUDA. The weights are constants of the program by
default; with `weights_as_argument=True` they are its first argument, a tuple of arrays
(`export_weights(model)`), so that one artifact serves every model of the same network. See
docs/functional.md.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from spinnet_jax import api
from spinnet_jax.descriptor import compilation
from spinnet_jax import errors
from spinnet_jax.descriptor import model as model_lib


def export_weights(model: api.ModelLike) -> tuple[jax.Array, ...]:
  """The weights argument of a program exported with `weights_as_argument=True`."""
  return tuple(jax.tree.leaves(model_lib.load_pretrained(model).params))


def export(model: api.ModelLike, num_points: int, num_keypoints: int, *,
           platforms: Sequence[str] = ("cpu", "cuda"), weights_as_argument: bool = False,
           normalize: bool = True, batch_size: int | None = None,
           precision: compilation.Precision = "float32") -> jax.export.Exported:
  """The describe program `(points, keypoints, key) -> descriptors` as a `jax.export.Exported`.

  Args:
    model: a preset name, a checkpoint path, or a loaded `SpinNetModel`.
    num_points: N, the rows of the cloud the program takes ((N, 3) float32, centred by you if
      its coordinates are large: the program is float32 throughout, as `make_describe_fn`).
    num_keypoints: K, the keypoints it takes ((K, 3) float32); it returns (K, 32) float32.
    platforms: the platforms to lower for ("cpu", "cuda", "rocm", "tpu"); the artifact runs on
      any of them, choosing its device code when called.
    weights_as_argument: take the weights as a first argument (`export_weights(model)`, a tuple
      of arrays in a fixed order) instead of baking them into the program.
    normalize: L2-normalise the descriptors.
    batch_size: patches per step of the program's loop (default: `make_describe_fn`'s for this
      machine's backend, 8 on CPU); it bounds the memory the program needs.
    precision: the network's arithmetic, "float32" or "bfloat16" (see `describe`).

  Returns:
    A `jax.export.Exported`; `.serialize()` gives bytes, `jax.export.deserialize(b).call(points,
    keypoints, key)` runs them (`call(weights, points, keypoints, key)` with
    `weights_as_argument`). `key` is a PRNG key such as `jax.random.key(0)`.
  """
  for value, name in ((num_points, "num_points"), (num_keypoints, "num_keypoints")):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
      raise errors.OptionError(f"{name} must be a positive integer (the program's fixed shape), "
                               f"got {value!r}.")
  loaded = model_lib.load_pretrained(model)
  fn = api.make_describe_fn(loaded, normalize=normalize, batch_size=batch_size,
                            precision=precision)
  params = fn.params
  treedef = jax.tree.structure(params)
  points = jax.ShapeDtypeStruct((num_points, 3), jnp.float32)
  keypoints = jax.ShapeDtypeStruct((num_keypoints, 3), jnp.float32)
  key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
  if weights_as_argument:
    def program(weights, points, keypoints, key):
      return fn.apply(jax.tree.unflatten(treedef, list(weights)), points, keypoints, key)
    weights = tuple(jax.ShapeDtypeStruct(w.shape, w.dtype) for w in jax.tree.leaves(params))
    args = (weights, points, keypoints, key)
  else:
    def program(points, keypoints, key):
      return fn(points, keypoints, key)
    args = (points, keypoints, key)
  return jax.export.export(jax.jit(program), platforms=tuple(platforms))(*args)
