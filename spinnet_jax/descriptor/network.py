"""SpinNet's neural feature extractor as a Flax NNX module.

A cylindrical volume (J, K, L, k_v, 3) goes through a shared point layer (Dense 3 -> 16, BatchNorm,
ReLU, max over the k_v points of each voxel), four cylindrical 3D convolutions that consume the
radial axis (9 -> 1 shells), seven dilated cylindrical 2D convolutions over (elevation, azimuth),
and a global max: a 32-d descriptor (docs/model.md section 3). "Cylindrical" means wrap-around
padding along azimuth only; elevation is zero-padded (it is not periodic) and the radial axis
is not padded.

For speed on CPU each 3x3x3 convolution is evaluated as one 2D convolution over (elevation,
azimuth) with the three radial slices stacked into channels: XLA:CPU runs that much faster than its
native 3D convolution (docs/speed.md). The arithmetic is the same cross-correlation. The zero
padding along elevation is done by the convolution itself, with one spare output row that keeps
XLA:CPU's slower YNNPACK fusion away from it under XLA's default options (`_convolve`). In inference
mode (`eval()`) every BatchNorm is folded into the layer before it (about 5 % faster, rounding-level
differences); in training mode they normalise with batch statistics as usual.

Precision is chosen per call (`precision=`): "float32" (the default, the parity mode) asks for
full float32 arithmetic in every convolution (`lax.Precision.HIGHEST`, so that GPUs do not fall
back to TF32); "bfloat16" rounds each convolution's inputs and kernel to bfloat16 and accumulates
in float32 (tensor cores on GPU; see docs/speed.md for what it costs and gains on CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spinnet_jax.errors import InputError

# (out channels, kernel, dilation, batch norm, relu) of the seven 2D layers.
CONV2D_LAYERS = ((128, 3, 1, True, True), (128, 3, 2, True, True), (64, 3, 2, True, True),
                 (64, 3, 4, True, True), (32, 2, 4, True, False), (32, 2, 8, True, False),
                 (32, 2, 16, False, False))
CONV3D_CHANNELS = (32, 32, 64, 64)
POINT_FEATURES = 16
DESCRIPTOR_DIM = 32
BN_MOMENTUM = 0.9  # Flax convention; equals torch's momentum 0.1.
BN_EPSILON = 1e-5
PRECISIONS = ("float32", "bfloat16")


def check_precision(precision: str) -> str:
  """Returns `precision` if it is one of PRECISIONS, else raises a ValueError saying which are."""
  if precision not in PRECISIONS:
    raise InputError(f"precision must be one of {PRECISIONS}, got {precision!r}.")
  return precision


def _convolve(x: jax.Array, kernel: jax.Array, dilation: int, pad: int,
              precision: str) -> jax.Array:
  """Cross-correlation of NHWC `x` (azimuth already wrapped) with zero padding `pad` on H.

  The zero padding along elevation happens inside the convolution, with one extra row below
  that is sliced off again. That row is the point: XLA:CPU hands a 2D NHWC convolution to its
  YNNPACK fusion (on by default in jaxlib 0.10) unless the output is larger than the input,
  and YNNPACK runs these convolutions slower than XLA's own (Eigen) one (docs/speed.md). With the
  extra row the network runs at Eigen speed under XLA's default options too, so it stays fast
  inside a user's own `jax.jit` (benchmarks/descriptor/api_speed.py;
  tests/descriptor/test_backend_paths.py checks the compiled program). The extra row costs 1/40 of
  the work and is never read.
  """
  if precision == "bfloat16":
    x, kernel, config = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), None
  else:
    # HIGHEST: full float32 on every backend. JAX's default on GPU is TF32 (10-bit mantissa),
    # which would break parity with the published model; on CPU it changes nothing.
    config = jax.lax.Precision.HIGHEST
  y = jax.lax.conv_general_dilated(x, kernel, (1, 1), ((pad, pad + 1), (0, 0)),
                                   rhs_dilation=(dilation, dilation),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                   precision=config, preferred_element_type=jnp.float32)
  return y[:, :-1]


def wrap_azimuth(x: jax.Array, pad: int, azimuth_axis: int) -> jax.Array:
  """Pads `pad` cells of wrap-around along azimuth (the only periodic axis)."""
  if pad == 0:
    return x
  widths = [(0, 0)] * x.ndim
  widths[azimuth_axis] = (pad, pad)
  return jnp.pad(x, widths, mode="wrap")


def _wrapped_buffer(x: jax.Array, azimuth_axis: int) -> jax.Array:
  """`wrap_azimuth(x, 1, azimuth_axis)` written as updates of one buffer, not as a concatenation.

  For the point layer's output: XLA fuses the producer of a concatenation into it, and the fused
  point layer then runs in scalar code. Written into a buffer, the point layer stays one
  vectorised loop over its own shape.
  """
  sectors = x.shape[azimuth_axis]
  shape = list(x.shape)
  shape[azimuth_axis] += 2
  start = [0] * x.ndim
  start[azimuth_axis] = 1
  out = jax.lax.dynamic_update_slice(jnp.zeros(shape, x.dtype), x, start)
  first = jax.lax.slice_in_dim(out, 1, 2, axis=azimuth_axis)
  last = jax.lax.slice_in_dim(out, sectors, sectors + 1, axis=azimuth_axis)
  start[azimuth_axis] = 0
  out = jax.lax.dynamic_update_slice(out, last, start)  # cell 0 <- sector L - 1
  start[azimuth_axis] = sectors + 1
  return jax.lax.dynamic_update_slice(out, first, start)  # cell L + 1 <- sector 0


def _scaled(kernel: jax.Array, bias: jax.Array, scale: jax.Array | None,
            shift: jax.Array | None) -> tuple[jax.Array, jax.Array]:
  """Kernel and bias of `conv(x) * scale + shift` (scale per output channel, the last axis)."""
  if scale is None:
    return kernel, bias
  return kernel * scale, bias * scale + shift


class CylindricalConv3d(nnx.Module):
  """3x3x3 convolution over (radial, elevation, azimuth): valid radially, cylindrical otherwise.

  Input (B, J, K, L, C_in) -> output (B, J - 2, K, L, C_out). The kernel is stored as
  (3, 3, 3, C_in, C_out) = (radial, elevation, azimuth, in, out), the layout of torch's Conv3d
  weight transposed by (2, 3, 4, 1, 0).
  """

  def __init__(self, in_features: int, out_features: int, *, rngs: nnx.Rngs):
    fan_in = 27 * in_features
    init = jax.nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
    self.kernel = nnx.Param(init(rngs.params(), (3, 3, 3, in_features, out_features)))
    bound = 1.0 / np.sqrt(fan_in)
    self.bias = nnx.Param(jax.random.uniform(rngs.params(), (out_features,), minval=-bound,
                                             maxval=bound))

  def __call__(self, x: jax.Array, kernel_scale: jax.Array | None = None,
               bias_shift: jax.Array | None = None, precision: str = "float32",
               wrapped: bool = False) -> jax.Array:
    """Convolves; `kernel_scale`/`bias_shift` apply a per-channel affine map to the output.

    `wrapped=True` says `x` already carries one cell of azimuth wrap-around on each side
    (L + 2 sectors); the output has L sectors either way.
    """
    if not wrapped:
      x = wrap_azimuth(x, 1, azimuth_axis=3)
    batch, shells, rings, sectors, channels = x.shape
    sectors -= 2
    out_shells = shells - 2
    # Stack the radial neighbours into channels: (B * (J - 2), K, L + 2, 3 * C_in), ordered
    # (radial offset, channel) to match the kernel reshaped below.
    stacked = jnp.concatenate([x[:, d:d + out_shells] for d in range(3)], axis=-1)
    stacked = stacked.reshape(batch * out_shells, rings, sectors + 2, 3 * channels)
    kernel, bias = _scaled(self.kernel[...], self.bias[...], kernel_scale, bias_shift)
    kernel = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(3, 3, 3 * channels, kernel.shape[-1])
    y = _convolve(stacked, kernel, 1, 1, precision) + bias
    return y.reshape(batch, out_shells, rings, sectors, -1)


class CylindricalConv2d(nnx.Module):
  """Dilated k x k convolution over (elevation, azimuth) that keeps the K x L size.

  Pads (k - 1) * dilation / 2 cells on each side (zeros along elevation, wrap-around along
  azimuth), as the published model does before every layer: the wrap-around before the
  convolution, the zeros inside it (`_convolve`).
  """

  def __init__(self, in_features: int, out_features: int, kernel_size: int, dilation: int, *,
               rngs: nnx.Rngs):
    if ((kernel_size - 1) * dilation) % 2:
      raise ValueError(f"kernel {kernel_size} with dilation {dilation} needs asymmetric padding.")
    self.kernel_size = kernel_size
    self.dilation = dilation
    fan_in = kernel_size * kernel_size * in_features
    init = jax.nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
    self.kernel = nnx.Param(init(rngs.params(), (kernel_size, kernel_size, in_features,
                                                 out_features)))
    bound = 1.0 / np.sqrt(fan_in)
    self.bias = nnx.Param(jax.random.uniform(rngs.params(), (out_features,), minval=-bound,
                                             maxval=bound))

  def __call__(self, x: jax.Array, kernel_scale: jax.Array | None = None,
               bias_shift: jax.Array | None = None, precision: str = "float32") -> jax.Array:
    """Convolves; `kernel_scale`/`bias_shift` apply a per-channel affine map to the output."""
    pad = (self.kernel_size - 1) * self.dilation // 2
    x = wrap_azimuth(x, pad, azimuth_axis=2)
    kernel, bias = _scaled(self.kernel[...], self.bias[...], kernel_scale, bias_shift)
    return _convolve(x, kernel, self.dilation, pad, precision) + bias


def _batch_norm(features: int, affine: bool, rngs: nnx.Rngs) -> nnx.BatchNorm:
  # Two-pass batch variance (use_fast_variance=False), as torch computes it. Flax's default
  # E[x^2] - E[x]^2 cancels catastrophically in float32 when a channel's mean is large against its
  # spread: on the golden patches three point-layer channels (|mean| ~ 1, std ~ 0.02) got a batch
  # variance of 0 and others 20-100x too much, which broke training-mode forward passes.
  return nnx.BatchNorm(features, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, use_scale=affine,
                       use_bias=affine, use_fast_variance=False, rngs=rngs)


class SpinNet(nnx.Module):
  """The SpinNet descriptor network: cylindrical volumes (B, J, K, L, k_v, 3) -> (B, 32).

  The output is the raw descriptor, not L2-normalised. `train()` makes every BatchNorm use batch
  statistics (and update its running averages); `eval()` uses the running averages.
  """

  def __init__(self, *, rngs: nnx.Rngs):
    # Point layer: a 1x1 convolution 3 -> 16 in the published model.
    bound = 1.0 / np.sqrt(3.0)
    self.point_kernel = nnx.Param(jax.random.uniform(rngs.params(), (3, POINT_FEATURES),
                                                     minval=-bound, maxval=bound))
    self.point_bias = nnx.Param(jax.random.uniform(rngs.params(), (POINT_FEATURES,),
                                                   minval=-bound, maxval=bound))
    self.point_norm = _batch_norm(POINT_FEATURES, True, rngs)
    channels = (POINT_FEATURES,) + CONV3D_CHANNELS
    self.conv3d = nnx.List([CylindricalConv3d(channels[i], channels[i + 1], rngs=rngs)
                            for i in range(len(CONV3D_CHANNELS))])
    self.norm3d = nnx.List([_batch_norm(c, False, rngs) for c in CONV3D_CHANNELS])
    conv2d, norm2d = [], []
    in_features = CONV3D_CHANNELS[-1]
    for out_features, kernel_size, dilation, has_norm, _ in CONV2D_LAYERS:
      conv2d.append(CylindricalConv2d(in_features, out_features, kernel_size, dilation,
                                      rngs=rngs))
      if has_norm:
        norm2d.append(_batch_norm(out_features, False, rngs))
      in_features = out_features
    self.conv2d = nnx.List(conv2d)
    self.norm2d = nnx.List(norm2d)

  def point_features(self, volume: jax.Array) -> jax.Array:
    """Point layer + max over each voxel's points: (B, J, K, L, k_v, 3) -> (B, J, K, L, 16)."""
    return self._point_features(volume[..., 0], volume[..., 1], volume[..., 2])

  def _point_features(self, x: jax.Array, y: jax.Array, z: jax.Array) -> jax.Array:
    w = self.point_kernel[...]
    bias = self.point_bias[...]
    folded = bool(self.point_norm.use_running_average)
    if folded:
      # BatchNorm with fixed statistics is affine, so it folds into the layer; ReLU is monotone,
      # so it commutes with the max and runs once per voxel instead of once per point.
      scale, shift = _folded_norm(self.point_norm)
      w, bias = w * scale, bias * scale + shift
    if folded:
      # The max over the k_v points as a chain of elementwise maxima, one point at a time: XLA:CPU
      # emits that as one vectorised loop over (voxel, feature), where `jnp.max(h, axis=-2)` became
      # a reduction it runs in scalar code (docs/speed.md).
      # Its consumer must not be a concatenation (`radial_features`, `_wrapped_buffer`).
      # Three broadcast multiply-adds rather than a 3-wide dot, so the (.., k_v, 16) embedding is
      # never stored (docs/speed.md).
      best = None
      for i in range(x.shape[-1]):
        h = (x[..., i, None] * w[0] + y[..., i, None] * w[1]) + z[..., i, None] * w[2]
        best = h if best is None else jnp.maximum(best, h)
      return jax.nn.relu(best + bias)
    h = (x[..., None] * w[0] + y[..., None] * w[1]) + z[..., None] * w[2]
    return jnp.max(jax.nn.relu(self.point_norm(h + bias)), axis=-2)

  def radial_features(self, features: jax.Array, precision: str = "float32") -> jax.Array:
    """The four 3D convolutions: (B, 9, K, L, 16) -> (B, K, L, 64)."""
    if features.shape[1] != 9:
      raise ValueError(f"SpinNet needs 9 radial shells, got a volume with {features.shape[1]}.")
    x = _wrapped_buffer(features, 3)
    for i, (conv, norm) in enumerate(zip(self.conv3d, self.norm3d)):
      x = jax.nn.relu(_conv_norm(conv, norm, x, precision, wrapped=i == 0))
    return x[:, 0]

  def feature_map(self, x: jax.Array, precision: str = "float32") -> jax.Array:
    """The seven 2D convolutions: (B, K, L, 64) -> (B, K, L, 32), before the global max."""
    norms = iter(self.norm2d)
    for conv, (_, _, _, has_norm, has_relu) in zip(self.conv2d, CONV2D_LAYERS):
      x = (_conv_norm(conv, next(norms), x, precision) if has_norm else
           conv(x, precision=precision))
      if has_relu:
        x = jax.nn.relu(x)
    return x

  def __call__(self, volume: jax.Array, precision: str = "float32") -> jax.Array:
    """Raw descriptors (B, 32) of volumes (B, J, K, L, k_v, 3); see `from_coordinates`."""
    if volume.ndim != 6 or volume.shape[-1] != 3:
      raise ValueError("SpinNet expects volumes of shape (B, J, K, L, k_v, 3), got "
                       f"{volume.shape}.")
    return self.from_coordinates(volume[..., 0], volume[..., 1], volume[..., 2], precision)

  def from_coordinates(self, x: jax.Array, y: jax.Array, z: jax.Array,
                       precision: str = "float32") -> jax.Array:
    """Raw descriptors (B, 32) of volumes given as planar x, y, z arrays (B, J, K, L, k_v).

    The same as calling the network on `stack([x, y, z], -1)`, without building that volume:
    the planar arrays of `spatial_transformer.voxel_coordinates` go straight into the point layer,
    which reads each coordinate once per feature from contiguous rows.

    Args:
      x, y, z: the volumes' coordinates, float32.
      precision: "float32" (default; full float32 convolutions on every backend, the parity
        mode) or "bfloat16" (convolution inputs and kernels rounded to bfloat16, float32
        accumulation; the point layer, BatchNorm, ReLU and max stay float32). Static: it selects
        the program, so pass it as a Python string, not a traced value.

    Returns:
      (B, 32) float32 descriptors, not L2-normalised.
    """
    check_precision(precision)
    if x.ndim != 5 or not x.shape == y.shape == z.shape:
      raise ValueError(f"SpinNet expects three (B, J, K, L, k_v) arrays, got {x.shape}, "
                       f"{y.shape}, {z.shape}.")
    features = self._point_features(x, y, z)
    features = self.feature_map(self.radial_features(features, precision), precision)
    return jnp.max(features, axis=(1, 2))


def unfilled_spinnet() -> SpinNet:
  """A SpinNet whose variables are shapes only, for loading weights into.

  `SpinNet(rngs=...)` runs about 40 random initialisers, each compiled on first use: a long
  start-up for values that loading weights overwrites at once. `nnx.eval_shape`
  builds the same structure without running them; every variable must then be filled (by
  `nnx.update` with a complete state) before the network is used.
  """
  return nnx.eval_shape(lambda: SpinNet(rngs=nnx.Rngs(0)))


def _folded_norm(norm: nnx.BatchNorm) -> tuple[jax.Array, jax.Array]:
  """(scale, shift) with norm(h) == h * scale + shift when `norm` uses its running averages."""
  scale = jax.lax.rsqrt(norm.var[...] + norm.epsilon)
  if norm.scale is not None:
    scale = scale * norm.scale[...]
  shift = -norm.mean[...] * scale
  if norm.bias is not None:
    shift = shift + norm.bias[...]
  return scale, shift


def _conv_norm(conv: "CylindricalConv3d | CylindricalConv2d", norm: nnx.BatchNorm,
               x: jax.Array, precision: str, **kwargs) -> jax.Array:
  """norm(conv(x)); in inference mode the BatchNorm is folded into the kernel and bias."""
  if not norm.use_running_average:
    return norm(conv(x, precision=precision, **kwargs))
  scale, shift = _folded_norm(norm)
  return conv(x, kernel_scale=scale, bias_shift=shift, precision=precision, **kwargs)


