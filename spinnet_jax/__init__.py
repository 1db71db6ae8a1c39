"""spinnet_jax: SpinNet rotation-invariant local descriptors for 3D point clouds, in JAX/Flax.

Quick use::

  import spinnet_jax
  descriptors = spinnet_jax.describe(points, keypoints, model="3dmatch")  # (K, 32)
"""

import os as _os

# XLA:CPU's YNNPACK fusions (on by default in jaxlib 0.10) kept only ~1.45 of 2 cores busy on the
# convolution stack here; switching them off made the network ~2x faster (benchmarks/describe.py).
# This only takes effect before JAX creates its CPU backend, and never overrides a user's own
# choice: set SPINNET_JAX_KEEP_XLA_FLAGS=1, or pass the flag yourself in XLA_FLAGS.
if (not _os.environ.get("SPINNET_JAX_KEEP_XLA_FLAGS")
    and "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get("XLA_FLAGS", "")):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") +
                              " --xla_cpu_experimental_ynn_fusion_type=").strip()

from spinnet_jax.api import (cylindrical_volume, describe, describe_patches, make_describe_fn)
from spinnet_jax.keypoints import sample_keypoints
from spinnet_jax.model import SpinNetModel, load_pretrained
from spinnet_jax.presets import PRESETS, Preset, get_preset

__all__ = [
    "PRESETS", "Preset", "SpinNetModel", "cylindrical_volume", "describe", "describe_patches",
    "get_preset", "load_pretrained", "make_describe_fn", "register", "sample_keypoints",
]
__version__ = "0.1.0"


def __getattr__(name: str):
  # `register` lives in the open3d-using registration module; importing it on first use keeps
  # `import spinnet_jax` free of open3d.
  if name == "register":
    from spinnet_jax.registration import register  # pylint: disable=g-import-not-at-top
    return register
  raise AttributeError(f"module 'spinnet_jax' has no attribute {name!r}")
