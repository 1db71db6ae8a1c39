"""spinnet_jax: SpinNet rotation-invariant local descriptors for 3D point clouds, in JAX/Flax.

Quick use::

  import spinnet_jax
  descriptors = spinnet_jax.describe(points, keypoints, model="3dmatch")  # (K, 32)
"""

from spinnet_jax.api import (cylindrical_volume, describe, describe_patches, make_describe_fn)
from spinnet_jax.model import SpinNetModel, load_pretrained
from spinnet_jax.presets import PRESETS, Preset, get_preset

__all__ = [
    "PRESETS", "Preset", "SpinNetModel", "cylindrical_volume", "describe", "describe_patches",
    "get_preset", "load_pretrained", "make_describe_fn",
]
__version__ = "0.1.0"
