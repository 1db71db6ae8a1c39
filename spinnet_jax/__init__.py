"""spinnet_jax: SpinNet rotation-invariant local descriptors for 3D point clouds, in JAX/Flax.

Quick use::

  import spinnet_jax
  descriptors = spinnet_jax.describe(points, keypoints, model="3dmatch")  # (K, 32)

Importing the package changes nothing in the process (no environment variables, loggers or XLA
flags); the XLA options our programs want are passed to each of them (`spinnet_jax.compilation`).
"""

from spinnet_jax.api import (DescribeFn, cylindrical_volume, describe, describe_patches,
                             make_describe_fn)
from spinnet_jax.compilation import enable_persistent_cache
from spinnet_jax.errors import SpinNetInputError
from spinnet_jax.exporting import export, export_weights
from spinnet_jax.keypoints import sample_keypoints
from spinnet_jax.model import SpinNetModel, load_pretrained
from spinnet_jax.presets import PRESETS, Preset, get_preset

__all__ = [
    "PRESETS", "DescribeFn", "Preset", "SpinNetInputError", "SpinNetModel", "cylindrical_volume",
    "describe", "describe_patches", "enable_persistent_cache", "export", "export_weights",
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
