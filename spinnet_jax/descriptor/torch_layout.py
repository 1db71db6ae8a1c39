"""The released PyTorch state dict mapped onto SpinNet's variables (names, transposes, shapes).

The published checkpoint stores `conv_net.ops` as one flat list of (conv, batch norm, relu)
modules and PyTorch's kernel layouts; `torch_state_dict_to_variables` walks it in the order the
network (`spinnet_jax.descriptor.network`) builds its layers and checks every shape.
"""

from __future__ import annotations

import numpy as np

from spinnet_jax.descriptor.network import CONV2D_LAYERS, CONV3D_CHANNELS, POINT_FEATURES
from spinnet_jax.errors import InputError


def torch_state_dict_to_variables(state_dict: dict[str, np.ndarray]) -> dict:
  """Maps the released PyTorch state dict onto SpinNet's variables as a nested pure dict.

  Args:
    state_dict: the official checkpoint's tensors as numpy arrays, `module.` prefix removed.

  Returns:
    A nested dict with the structure of `nnx.to_pure_dict(nnx.state(SpinNet(...)))`, ready for
    `nnx.replace_by_pure_dict` (parameters and BatchNorm running statistics).

  Raises:
    ValueError: naming every missing key or mismatched shape.
  """
  problems = []

  def take(key, shape, transpose=None):
    if key not in state_dict:
      problems.append(f"missing {key}")
      return np.zeros(shape, np.float32)
    value = np.asarray(state_dict[key], np.float32)
    if transpose is not None:
      value = value.transpose(transpose)
    if value.shape != tuple(shape):
      problems.append(f"{key}: expected shape {tuple(shape)} after conversion, got {value.shape}")
      return np.zeros(shape, np.float32)
    return value

  def norm(prefix, features, affine):
    out = {"mean": take(f"{prefix}.running_mean", (features,)),
           "var": take(f"{prefix}.running_var", (features,))}
    if affine:
      out["scale"] = take(f"{prefix}.weight", (features,))
      out["bias"] = take(f"{prefix}.bias", (features,))
    return out

  variables = {
      "point_kernel": take("xyz_raising.weight", (1, 1, 3, POINT_FEATURES),
                           (2, 3, 1, 0)).reshape(3, POINT_FEATURES),
      "point_bias": take("xyz_raising.bias", (POINT_FEATURES,)),
      "point_norm": norm("bn_xyz_raising", POINT_FEATURES, True),
      "conv3d": {}, "norm3d": {}, "conv2d": {}, "norm2d": {},
  }
  # conv_net.ops is a flat list of (conv, batch norm, relu) modules; relus hold no tensors.
  op = 0
  channels = (POINT_FEATURES,) + CONV3D_CHANNELS
  for i, out_features in enumerate(CONV3D_CHANNELS):
    variables["conv3d"][i] = {
        "kernel": take(f"conv_net.ops.{op}.weight", (3, 3, 3, channels[i], out_features),
                       (2, 3, 4, 1, 0)),
        "bias": take(f"conv_net.ops.{op}.bias", (out_features,))}
    variables["norm3d"][i] = norm(f"conv_net.ops.{op + 1}", out_features, False)
    op += 3
  in_features, norm_index = CONV3D_CHANNELS[-1], 0
  for i, (out_features, kernel_size, _, has_norm, has_relu) in enumerate(CONV2D_LAYERS):
    variables["conv2d"][i] = {
        "kernel": take(f"conv_net.ops.{op}.weight",
                       (kernel_size, kernel_size, in_features, out_features), (2, 3, 1, 0)),
        "bias": take(f"conv_net.ops.{op}.bias", (out_features,))}
    op += 1
    if has_norm:
      variables["norm2d"][norm_index] = norm(f"conv_net.ops.{op}", out_features, False)
      norm_index += 1
      op += 1
    if has_relu:
      op += 1
    in_features = out_features
  if problems:
    raise InputError("The state dict does not match SpinNet's architecture: " +
                     "; ".join(problems))
  return variables
