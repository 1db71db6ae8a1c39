"""Throughput and peak memory of `describe_patches` for the 3dmatch preset.

Prints, for batch sizes 1, 8 and 32: patches/second of the spatial point transformer alone, the
network alone and end to end (median of several timed calls after compilation), the network's
achieved GFLOP/s (5.65 GFLOP per patch on the 9 x 40 x 80 grid), and the peak resident memory of a
fresh process running that batch size; then a large float32 matmul's GFLOP/s for scale.

Run:  python benchmarks/describe.py [--repeats 5] [--batch_sizes 1,8,32]
Uses the golden 3DMatch patches from ../shared when present, else random patches.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import time

NETWORK_GFLOP_PER_PATCH = 5.65
ROOT = pathlib.Path(__file__).resolve().parent.parent


def _patches(num: int):
  import numpy as np  # pylint: disable=g-import-not-at-top
  golden = ROOT.parent / "shared" / "golden" / "spinnet_3dmatch_golden.npz"
  if golden.exists():
    with np.load(golden) as f:
      base = f["patches"]
  else:
    rng = np.random.default_rng(0)
    base = rng.normal(size=(48, 2048, 3)).astype(np.float32) * 0.1 + np.array([0, 0, 2], np.float32)
  reps = -(-num // base.shape[0])
  return np.concatenate([base] * reps)[:num]


def _time(fn, repeats: int) -> float:
  fn()  # compile and warm up
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return statistics.median(times)


def _model():
  from flax import nnx  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  try:
    return spinnet_jax.load_pretrained("3dmatch", download=False)
  except Exception:  # pylint: disable=broad-except
    net = spinnet_jax.network.SpinNet(rngs=nnx.Rngs(0))
    net.eval()
    return spinnet_jax.model.SpinNetModel(net, spinnet_jax.get_preset("3dmatch"), "random")


def measure(batch: int, repeats: int) -> dict:
  """Times one batch size in this process; returns figures as a dict."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from flax import nnx  # pylint: disable=g-import-not-at-top
  from spinnet_jax import compilation, spatial_transformer  # pylint: disable=g-import-not-at-top
  from spinnet_jax.presets import get_preset  # pylint: disable=g-import-not-at-top

  preset = get_preset("3dmatch")
  patches = jnp.asarray(_patches(batch))
  model = _model()
  graphdef, state = nnx.split(model.network)
  # With the XLA options describe's own programs use (spinnet_jax.compilation).
  transformer = compilation.Program(
      lambda p: spatial_transformer.cylindrical_volume(p, preset), "transformer")
  network = compilation.Program(lambda s, v: nnx.merge(graphdef, s)(v), "network")
  # End to end is what describe/describe_patches run per chunk: centred patches -> descriptors.
  keypoints = patches[:, -1]
  offsets = patches - keypoints[:, None]
  volume = transformer(patches).block_until_ready()
  t_transformer = _time(lambda: transformer(patches).block_until_ready(), repeats)
  t_network = _time(lambda: network(state, volume).block_until_ready(), repeats)
  t_total = _time(lambda: model.describe_offsets(offsets, keypoints).block_until_ready(), repeats)
  peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  return {"batch": batch, "transformer_patches_per_s": batch / t_transformer,
          "network_patches_per_s": batch / t_network, "end_to_end_patches_per_s": batch / t_total,
          "network_gflops": NETWORK_GFLOP_PER_PATCH * batch / t_network, "peak_rss_mb": peak_mb,
          "backend": jax.default_backend(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "compiler_options": compilation.compiler_options()}


def matmul_gflops(size: int = 4096, repeats: int = 5) -> float:
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
  mm = jax.jit(lambda x, y: x @ y)
  return 2 * size**3 / _time(lambda: mm(a, b).block_until_ready(), repeats) / 1e9


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch_sizes", default="1,8,32")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--single", type=int, help=argparse.SUPPRESS)  # child process mode
  args = parser.parse_args()
  if args.single:
    print(json.dumps(measure(args.single, args.repeats)))
    return
  rows = []
  for batch in [int(b) for b in args.batch_sizes.split(",")]:
    # A fresh process per batch size, so that peak memory belongs to that batch size alone.
    out = subprocess.run([sys.executable, __file__, "--single", str(batch), "--repeats",
                          str(args.repeats)], capture_output=True, text=True, check=True,
                         env=dict(os.environ))
    rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
  print(f"backend: {rows[0]['backend']}   XLA_FLAGS={rows[0]['xla_flags']!r}   "
        f"per-program options {rows[0]['compiler_options']}   "
        f"load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
  print(f"{'batch':>5} {'transformer/s':>14} {'network/s':>10} {'end-to-end/s':>13} "
        f"{'net GFLOP/s':>12} {'peak RSS MB':>12}")
  for r in rows:
    print(f"{r['batch']:>5} {r['transformer_patches_per_s']:>14.2f} {r['network_patches_per_s']:>10.2f}"
          f" {r['end_to_end_patches_per_s']:>13.2f} {r['network_gflops']:>12.1f} {r['peak_rss_mb']:>12.0f}")
  if len(rows) > 1:
    growth = (rows[-1]["peak_rss_mb"] - rows[0]["peak_rss_mb"]) / (rows[-1]["batch"] - rows[0]["batch"])
    print(f"peak memory growth per patch in a batch: {growth:.1f} MB")
  print(f"float32 matmul 4096^3: {matmul_gflops():.1f} GFLOP/s")


if __name__ == "__main__":
  main()
