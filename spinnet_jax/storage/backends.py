"""Descriptor backends: a named descriptor function and the identity that keys its cache entries.

`evaluate.py` and `spinnet-register --cache_dir` both describe through a `DescriptorBackend`, so
a fragment described by one is a cache hit for the other (`storage/descriptor_cache.py` keys an
entry by the backend's identity). `spinnet_backend` builds SpinNet's; the evaluation adds the FPFH
baseline (`spinnet_jax.evaluation.runner.fpfh_backend`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Callable, Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class DescriptorBackend:
  """A named descriptor function `(points, keypoints, seed) -> (K, D)`; `identity` keys the cache.

  `precision` is the network arithmetic of a learned descriptor (None where there is no such
  choice, as for FPFH); it is part of `identity`, so descriptors of two precisions never share a
  cache entry.
  """

  identity: str
  describe: Callable[[np.ndarray, np.ndarray, int], np.ndarray]
  name: str = "spinnet"
  preset: Optional[object] = None
  label: str = ""
  precision: Optional[str] = None


def spinnet_backend(model="3dmatch", *, batch_size: Optional[int] = None,
                    preset=None, precision: str = "float32") -> DescriptorBackend:
  """SpinNet descriptors from a preset name, a weights/checkpoint path or a loaded model.

  The model is loaded once here, so fragments do not reload it. `precision` is the network's
  arithmetic ("float32", the parity default, or "bfloat16"; see `spinnet_jax.describe`).
  """
  from spinnet_jax import api  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import network  # pylint: disable=g-import-not-at-top
  network.check_precision(precision)
  loaded = model_lib.load_pretrained(model, preset=preset)
  identity = (f"spinnet:{loaded.source}|{loaded.preset.name}|{_weights_digest(loaded)}|"
              f"{precision}")

  def describe(points, keypoints, seed):
    return np.asarray(api.describe(points, keypoints, model=loaded, seed=seed,
                                           batch_size=batch_size, precision=precision))

  # The float32 label stays the one results and tables have always shown.
  label = f"SpinNet ({loaded.preset.name}{'' if precision == 'float32' else ', ' + precision})"
  return DescriptorBackend(identity=identity, describe=describe, name="spinnet",
                           preset=loaded.preset, label=label, precision=precision)


def _weights_digest(loaded) -> str:
  """A short hash of the network's variables and geometry (a training run's weights change)."""
  import jax  # pylint: disable=g-import-not-at-top
  from flax import nnx  # pylint: disable=g-import-not-at-top
  h = hashlib.sha1(repr(dataclasses.asdict(loaded.preset)).encode())
  for leaf in jax.tree_util.tree_leaves(nnx.state(loaded.network)):
    h.update(np.asarray(leaf).tobytes())
  return h.hexdigest()[:16]
