"""A loaded SpinNet: network weights plus the preset they are used with, and how to load one.

`load_pretrained` accepts a preset name (official weights, fetched into the cache on first use),
an official PyTorch checkpoint file, a model directory written by `checkpoints.save_model`, a
training workdir (its best checkpoint), or an already loaded model.
"""

from __future__ import annotations

import functools
import logging
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spinnet_jax.descriptor import compilation
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import presets as presets_lib
from spinnet_jax.descriptor import programs
from spinnet_jax.descriptor import torch_layout
from spinnet_jax.weights import torch_checkpoint
from spinnet_jax.weights import released as weights_lib
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)


class SpinNetModel:
  """SpinNet weights and the geometry they are used with; immutable.

  The weights are values: a pytree of `jax.Array`s beside the network's structure, never live
  Flax variables. A model (a cached released one included) cannot be changed by its users:
  `params` hands out a new container over the (immutable) arrays each time, so neither
  `m.params["point_kernel"][...] = 0` (a TypeError: jax arrays are immutable) nor
  `m.params["point_kernel"] = 0` (it changes only that copy) reaches the model, and `network`
  builds a fresh Flax module whose in-place changes stay in that module.

  Attributes:
    preset: the patch and grid geometry.
    source: where the weights came from (for logs and result files).
    params: the network's variables as an `nnx.State` whose leaves are plain jax.Arrays (no
      `nnx.Variable`s), for pure functions such as `make_describe_fn(model).apply`;
      `nnx.merge(model.graphdef, model.params)` gives a module with its own variables.
    graphdef: the network's structure, as `nnx.split` gives it.
  """

  __slots__ = ("_params", "graphdef", "preset", "source")
  graphdef: nnx.GraphDef
  preset: presets_lib.Preset
  source: str

  def __init__(self, network: network_lib.SpinNet, preset: presets_lib.Preset, source: str):
    graphdef, params = nnx.split(network)
    # Pure values: the Variables are dropped, so later in-place changes to `network` (training,
    # `nnx.update`) do not reach this model. Converted weights arrive as numpy arrays, which
    # can be written in place, so every leaf becomes a (fresh, immutable) jax.Array here.
    params = jax.tree.map(lambda x: jnp.array(x, copy=True), nnx.as_pure(params))
    for name, value in (("graphdef", graphdef), ("_params", params), ("preset", preset),
                        ("source", source)):
      object.__setattr__(self, name, value)

  def __setattr__(self, name, value):
    raise AttributeError(f"SpinNetModel is immutable; use with_preset() or build a new model "
                         f"instead of setting {name!r}.")

  def __repr__(self) -> str:
    return f"SpinNetModel(preset={self.preset.name!r}, source={self.source!r})"

  @property
  def params(self) -> nnx.State:
    """The weights: a new `nnx.State` container over the model's immutable jax.Arrays."""
    return jax.tree.map(lambda x: x, self._params)

  @property
  def network(self) -> network_lib.SpinNet:
    """A fresh Flax module holding the weights (changing it does not change the model)."""
    # The params hold plain arrays, so nnx.merge makes new Variables for this module alone.
    return nnx.merge(self.graphdef, self._params)

  def with_preset(self, preset: str | presets_lib.Preset) -> "SpinNetModel":
    """The same weights used with another geometry (the network is fully convolutional)."""
    return SpinNetModel(self.network, presets_lib.get_preset(preset), self.source)

  def describe_offsets(self, offsets: jax.Array | np.ndarray,
                       keypoints: jax.Array | np.ndarray, *,
                       precision: compilation.Precision = "float32") -> jax.Array:
    """Raw descriptors (B, 32) of centred patches (B, n, 3) and their keypoints (B, 3).

    Runs one compiled program per (network structure, preset, precision, batch shape), shared by
    every model of that structure, with the batch split across `jax.local_devices()`; B must be
    a multiple of the number of local devices (`describe` pads for you). `precision` is the
    network's arithmetic, "float32" (parity) or "bfloat16" (see `spinnet_jax.describe`).
    """
    return programs.network_program(self.graphdef, self.preset, precision)(self._params, offsets,
                                                                   keypoints)


# The preset each release's weights go with, by release name and by the name a file carries.
_PRESET_FOR_WEIGHTS = {"3dmatch": "3dmatch", "kitti": "kitti"}


def _preset_for_checkpoint_file(path: pathlib.Path) -> presets_lib.Preset:
  """The preset of weights given by path: an official file by its SHA-256, else by its name.

  Both releases have the same tensor shapes, so the content decides where it can (KITTI weights
  saved as `3DMatch_best.pkl` still get the kitti preset); any other file is matched by name.
  """
  official = weights_lib.official_weights_for_sha256(weights_lib.sha256_file(path))
  if official is not None:
    preset = _PRESET_FOR_WEIGHTS[official.name.lower()]
    if official.name.lower() not in path.stem.lower():
      logger.warning("%s holds the official %s weights (by its SHA-256), whatever its name says; "
                     "using the %s preset (pass preset=... to choose another).", path,
                     official.filename, preset)
    return presets_lib.get_preset(preset)
  stem = path.stem.lower()
  for key, preset in _PRESET_FOR_WEIGHTS.items():
    if key in stem:
      logger.info("%s is not an official release file (its SHA-256 matches neither); choosing the "
                  "%s preset from its file name. Pass preset=... if that is wrong.", path, preset)
      return presets_lib.get_preset(preset)
  raise InputError(f"Cannot tell which preset goes with {path}: it is not an official release "
                   f"file and its name names neither release; pass preset=..., one of "
                   f"{sorted(presets_lib.PRESETS)}.")


def network_from_state_dict(state_dict: dict) -> network_lib.SpinNet:
  """A SpinNet in inference mode holding the tensors of an official PyTorch state dict."""
  network = network_lib.unfilled_spinnet()
  state = nnx.state(network)
  nnx.replace_by_pure_dict(state, torch_layout.torch_state_dict_to_variables(state_dict))
  nnx.update(network, state)
  network.eval()
  return network


@functools.lru_cache(maxsize=8)
def _official(preset_name: str, download: bool) -> SpinNetModel:
  preset = presets_lib.get_preset(preset_name)
  path = weights_lib.fetch_official_weights(preset.weights, download=download)
  network = network_from_state_dict(torch_checkpoint.read_torch_state_dict(path))
  return SpinNetModel(network, preset, f"official {path.name} ({preset.name} preset)")


def load_pretrained(name_or_path: "str | os.PathLike | SpinNetModel", *,
                    preset: str | presets_lib.Preset | None = None,
                    download: bool = True) -> SpinNetModel:
  """Loads SpinNet weights with their geometry.

  Args:
    name_or_path: a preset name ("3dmatch", "eth", "kitti", "kitti_to_3dmatch",
      "3dmatch_to_kitti": the released weights it goes with, from `$SPINNET_JAX_HOME` or
      downloaded once), an official checkpoint file (`3DMatch_best.pkl`), a directory written by
      `spinnet_jax.descriptor.checkpoints.save_model`, a training workdir (its best checkpoint), or
      a model.
    preset: use the weights with this geometry instead of their own.
    download: allow downloading official weights that are not in the cache.

  Returns:
    A `SpinNetModel` in inference mode.
  """
  if isinstance(name_or_path, SpinNetModel):
    model = name_or_path
  elif isinstance(name_or_path, str) and name_or_path in presets_lib.PRESETS:
    model = _official(name_or_path, download)
  else:
    path = pathlib.Path(name_or_path).expanduser()
    if not path.exists():
      raise FileNotFoundError(
          f"No model at {path}: expected a preset name (one of {sorted(presets_lib.PRESETS)}), an "
          "official checkpoint file such as 3DMatch_best.pkl, or a checkpoint directory."
          f"{presets_lib.did_you_mean(str(name_or_path))}")
    if path.is_dir():
      model = restore_model(path)
    else:
      network = network_from_state_dict(torch_checkpoint.read_torch_state_dict(path))
      model = SpinNetModel(network, preset and presets_lib.get_preset(preset) or
                           _preset_for_checkpoint_file(path), f"checkpoint file {path}")
  if preset is not None and presets_lib.get_preset(preset) != model.preset:
    model = model.with_preset(preset)
  return model


def restore_model(path: "str | os.PathLike") -> SpinNetModel:
  """Loads a `SpinNetModel` from a model directory or a training workdir (checksums verified).

  Args:
    path: a directory written by `checkpoints.save_model`; or a training workdir (or its
      `checkpoints/` folder), in which case the checkpoint with the lowest validation loss is
      loaded; or one step folder `<workdir>/checkpoints/<step>`.

  Returns:
    A `SpinNetModel` in inference mode (BatchNorm uses the running averages).

  Raises:
    checkpoints.CheckpointIntegrityError: a file of the checkpoint differs from the checksum
      recorded when it was saved (the message names the step, the file and what to do).
  """
  # Imported here, not at the top: orbax is heavy and only checkpoint directories need it.
  # checkpoints.py never imports this module, so there is no import cycle.
  from spinnet_jax.descriptor import checkpoints  # pylint: disable=g-import-not-at-top
  network, preset, source = checkpoints.restore_network(path)
  return SpinNetModel(network=network, preset=preset, source=source)


def normalize(descriptors: jax.Array) -> jax.Array:
  """L2-normalises descriptors along the last axis (an all-zero row stays zero)."""
  norm = jnp.linalg.norm(descriptors, axis=-1, keepdims=True)
  return descriptors / jnp.maximum(norm, 1e-12)
