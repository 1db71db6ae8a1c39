"""spinnet_jax: SpinNet rotation-invariant local descriptors for 3D point clouds, in JAX/Flax.

Quick use::

  import spinnet_jax
  descriptors = spinnet_jax.describe(points, keypoints, model="3dmatch")  # (K, 32)

Importing the package changes nothing in the process (no environment variables, loggers or XLA
flags); the XLA options our programs want are passed to each of them
(`spinnet_jax.descriptor.compilation`). Its names are imported on first use, so that a command
(`spinnet-register --help`, a mistyped flag) or `spinnet_jax.io` starts without JAX or open3d.
"""

import importlib

# Each public name and the module that defines it, imported when the name is first read.
_WHERE = {
    "DescribeFn": "spinnet_jax.api", "cylindrical_volume": "spinnet_jax.api",
    "describe": "spinnet_jax.api", "describe_patches": "spinnet_jax.api",
    "make_describe_fn": "spinnet_jax.api",
    "enable_persistent_cache": "spinnet_jax.descriptor.compilation",
    "describe_files": "spinnet_jax.storage.describe_many",
    "RegistrationError": "spinnet_jax.errors", "SpinNetInputError": "spinnet_jax.errors",
    "export": "spinnet_jax.exporting", "export_weights": "spinnet_jax.exporting",
    "sample_keypoints": "spinnet_jax.keypoints",
    "SpinNetModel": "spinnet_jax.descriptor.model",
    "load_pretrained": "spinnet_jax.descriptor.model",
    "PRESETS": "spinnet_jax.descriptor.presets", "Preset": "spinnet_jax.descriptor.presets",
    "get_preset": "spinnet_jax.descriptor.presets",
    "__version__": "spinnet_jax.version",
    # `register`, `register_many` and `reconstruct` use open3d.
    "register": "spinnet_jax.registration.pipeline",
    "register_many": "spinnet_jax.registration.pipeline",
    "reconstruct": "spinnet_jax.registration.scene",
}

__all__ = [
    "PRESETS", "DescribeFn", "Preset", "RegistrationError", "SpinNetInputError", "SpinNetModel",
    "cylindrical_volume", "describe", "describe_files", "describe_patches",
    "enable_persistent_cache", "export", "export_weights", "get_preset", "io", "load_pretrained",
    "make_describe_fn", "reconstruct", "register", "register_many", "sample_keypoints",
]


def __getattr__(name: str):
  if name == "io":  # read_point_cloud, read_transform (open3d only when a file needs it)
    return importlib.import_module("spinnet_jax.io")
  if name not in _WHERE:
    raise AttributeError(f"module 'spinnet_jax' has no attribute {name!r}")
  value = getattr(importlib.import_module(_WHERE[name]), name)
  globals()[name] = value  # later reads skip this function
  return value


def __dir__():
  return sorted(set(globals()) | set(__all__))
