"""Layouts for SpinNet's cylindrical convolutions under XLA:CPU, per layer, defaults vs YNNPACK off.

Each of the 11 convolutions of the 3dmatch network (batch 8; the 3x3x3 ones as 2D convolutions with
the radial slices in channels, as `network.py` runs them) is computed five ways from the same
unpadded input: `conv` (exactly what the network runs: `network.wrap_azimuth`, then
`network._convolve`, the convolution that zero-pads elevation itself with one spare output row that
is sliced off), and four layouts on the fully padded input (azimuth wrapped, elevation zero-padded)
followed by valid taps: `shift` (one dot per tap on a shifted slice of the input, summed), `im2col`
(the taps concatenated into channels, one dot), `outshift` (one dot to all taps' outputs, then a
shifted sum of the outputs), and `outshift` with bfloat16 inputs (where XLA:CPU's AMX dots would
pay). Each is compiled with XLA's default options and with YNNPACK fusions off, checked against
`conv`, and timed interleaved, best of `--repeats`. Prints GFLOP/s per layer and the total time per
variant, with the load average.

Run:  python benchmarks/descriptor/conv_layouts.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

BATCH = 8
# (name, 2D batch, in channels, out channels, kernel, dilation) of the network's convolutions.
LAYERS = (("3d-1", BATCH * 7, 48, 32, 3, 1), ("3d-2", BATCH * 5, 96, 32, 3, 1),
          ("3d-3", BATCH * 3, 96, 64, 3, 1), ("3d-4", BATCH, 192, 64, 3, 1),
          ("2d-1", BATCH, 64, 128, 3, 1), ("2d-2", BATCH, 128, 128, 3, 2),
          ("2d-3", BATCH, 128, 64, 3, 2), ("2d-4", BATCH, 64, 64, 3, 4),
          ("2d-5", BATCH, 64, 32, 2, 4), ("2d-6", BATCH, 32, 32, 2, 8),
          ("2d-7", BATCH, 32, 32, 2, 16))


def _variants():
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import network  # pylint: disable=g-import-not-at-top

  convolve = network._convolve  # pylint: disable=protected-access

  def conv(x, w, d):
    pad = (w.shape[0] - 1) * d // 2
    return convolve(network.wrap_azimuth(x, pad, 2), w, d, pad, "float32")

  def padded(x, w, d):
    """The fully padded input of the layouts below (azimuth wrapped, elevation zero-padded)."""
    k = w.shape[0]
    p = (k - 1) * d // 2
    x_padded = jnp.pad(network.wrap_azimuth(x, p, 2), ((0, 0), (p, p), (0, 0), (0, 0)))
    return x_padded, k, x.shape[1], x.shape[2]

  def taps(x, k, d, h, v):
    return [x[:, i * d:i * d + h, j * d:j * d + v, :] for i in range(k) for j in range(k)]

  def shift(x, w, d):
    x, k, h, v = padded(x, w, d)
    return sum(jnp.einsum("bhwc,co->bhwo", t, w.reshape(k * k, *w.shape[2:])[n])
               for n, t in enumerate(taps(x, k, d, h, v)))

  def im2col(x, w, d):
    x, k, h, v = padded(x, w, d)
    return jnp.einsum("bhwc,co->bhwo", jnp.concatenate(taps(x, k, d, h, v), -1),
                      w.reshape(-1, w.shape[-1]))

  def outshift(x, w, d, dtype=jnp.float32):
    x, k, h, v = padded(x, w, d)
    n, hp, wp, c = x.shape
    ww = jnp.transpose(w, (2, 0, 1, 3)).reshape(c, -1).astype(dtype)
    z = jnp.dot(x.reshape(-1, c).astype(dtype), ww, preferred_element_type=jnp.float32)
    z = z.reshape(n, hp, wp, k * k, -1)
    return sum(z[:, i * d:i * d + h, j * d:j * d + v, i * k + j]
               for i in range(k) for j in range(k))

  return {"conv": conv, "shift": shift, "im2col": im2col, "outshift": outshift,
          "outshift_bf16": lambda x, w, d: outshift(x, w, d, jnp.bfloat16)}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from describe import OPTIONS, best_times  # pylint: disable=g-import-not-at-top

  totals = {}
  for name, n, cin, cout, k, d in LAYERS:
    x = jax.random.normal(jax.random.key(0), (n, 40, 80, cin))
    w = jax.random.normal(jax.random.key(1), (k, k, cin, cout)) * 0.1
    fns = {(v, o): jax.jit(lambda x, w, f=f, d=d: f(x, w, d), compiler_options=opts)
           for v, f in _variants().items() for o, opts in OPTIONS.items()}
    reference = np.asarray(fns[("conv", "ynn_off")](x, w))
    for key, fn in fns.items():
      tol = 0.05 if "bf16" in key[0] else 1e-3
      np.testing.assert_allclose(np.asarray(fn(x, w)), reference, rtol=tol, atol=tol * 10)
    times = best_times({key: (lambda f=fn: f(x, w).block_until_ready())
                        for key, fn in fns.items()}, args.repeats)
    flop = 2 * n * 40 * 80 * k * k * cin * cout
    print(name, " ".join(f"{v}/{o}:{flop / t / 1e9:.0f}" for (v, o), t in times.items()),
          flush=True)
    for key, t in times.items():
      totals[key] = totals.get(key, 0.0) + t
  print("total ms per batch of 8:", {f"{v}/{o}": round(t * 1e3) for (v, o), t in totals.items()})
  print(f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
  main()
