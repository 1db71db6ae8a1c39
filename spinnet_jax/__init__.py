"""spinnet_jax: SpinNet rotation-invariant local descriptors for 3D point clouds, in JAX/Flax.

Quick use::

  import spinnet_jax
  descriptors = spinnet_jax.describe(points, keypoints, model="3dmatch")  # (K, 32)

Importing the package changes nothing in the process (no environment variables, loggers or XLA
flags); the XLA options our programs want are passed to each of them
(`spinnet_jax.descriptor.compilation`).
"""

from spinnet_jax.api import (DescribeFn, cylindrical_volume, describe, describe_patches,
                             make_describe_fn)
from spinnet_jax import io  # read_point_cloud, read_transform (open3d only when a file needs it)
from spinnet_jax.descriptor.compilation import enable_persistent_cache
from spinnet_jax.storage.describe_many import describe_files
from spinnet_jax.errors import RegistrationError, SpinNetInputError
from spinnet_jax.exporting import export, export_weights
from spinnet_jax.keypoints import sample_keypoints
from spinnet_jax.descriptor.model import SpinNetModel, load_pretrained
from spinnet_jax.descriptor.presets import PRESETS, Preset, get_preset
from spinnet_jax.version import __version__

__all__ = [
    "PRESETS", "DescribeFn", "Preset", "RegistrationError", "SpinNetInputError", "SpinNetModel", "cylindrical_volume",
    "describe", "describe_files", "describe_patches", "enable_persistent_cache", "export",
    "export_weights", "get_preset", "io", "load_pretrained", "make_describe_fn", "reconstruct",
    "register", "register_many", "sample_keypoints",
]


def __getattr__(name: str):
  # `register`, `register_many` and `reconstruct` use open3d; importing their modules on first
  # use keeps `import spinnet_jax` free of open3d.
  if name in ("register", "register_many"):
    from spinnet_jax.registration import pipeline  # pylint: disable=g-import-not-at-top
    return getattr(pipeline, name)
  if name == "reconstruct":
    from spinnet_jax.registration import scene  # pylint: disable=g-import-not-at-top
    return scene.reconstruct
  raise AttributeError(f"module 'spinnet_jax' has no attribute {name!r}")
