"""Throughput and peak memory of SpinNet's descriptor pipeline (3dmatch preset), per precision.

For each batch size and precision ("float32", the parity mode, and "bfloat16") a fresh process
times, after compilation: the spatial point transformer alone (as `describe` runs it, and under
`jax.vmap` over the batch), the network alone, and end to end (centred patches -> descriptors, what
`describe`/`describe_patches` run per chunk); the network's achieved GFLOP/s (5.65 GFLOP per patch
on the 9 x 40 x 80 grid); and the peak resident memory of that process after the end-to-end
program alone has run (before the other variants are compiled). Every jitted function is
compiled twice in the same process, with XLA's default options and with YNNPACK fusions off
(`compiler_options={"xla_cpu_experimental_ynn_fusion_type": ""}`), and the two are timed
interleaved, best of `--repeats`, because the machine may be shared. Then the float32 matmul rate
of the same run, the load average and the CPU model with its vector/matrix extensions (AVX-512,
AMX: figures from different CPUs are not comparable).

Run:  python benchmarks/descriptor/describe.py [--repeats 5] [--batch_sizes 1,8,32]
          [--precisions ...]
Uses the golden 3DMatch patches from ../shared when present, else random patches.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

NETWORK_GFLOP_PER_PATCH = 5.65
ROOT = pathlib.Path(__file__).resolve().parents[2]
OPTIONS = {"defaults": None, "ynn_off": {"xla_cpu_experimental_ynn_fusion_type": ""}}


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


def best_times(fns: dict, repeats: int) -> dict:
  """Best wall time of each zero-argument function, called interleaved after one warm-up each."""
  for fn in fns.values():
    fn()
  best = {name: float("inf") for name in fns}
  for _ in range(repeats):
    for name, fn in fns.items():
      start = time.perf_counter()
      fn()
      best[name] = min(best[name], time.perf_counter() - start)
  return best


def _network(download: bool = False):
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  try:
    return spinnet_jax.load_pretrained("3dmatch", download=download).network
  except Exception:  # pylint: disable=broad-except
    from spinnet_jax.descriptor import initialisation  # pylint: disable=g-import-not-at-top
    network = initialisation.random_spinnet(0)
    network.eval()
    return network


def measure(batch: int, precision: str, repeats: int) -> dict:
  """Times one batch size and precision in this process; returns figures as a dict."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from flax import nnx  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      spatial_transformer as st)
  from spinnet_jax.descriptor import voxel_query
  from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top

  preset = get_preset("3dmatch")
  patches = jnp.asarray(_patches(batch))
  keypoints = patches[:, -1]
  offsets = patches - keypoints[:, None]
  graphdef, state = nnx.split(_network())

  def transformer(o, k):
    return st.voxel_coordinates(o, k, preset)

  def transformer_vmap(o, k):
    # What a user's jax.vmap over patches makes of the per-patch query.
    aligned = jax.vmap(lambda a, b: st.aligned_patch(a, b, preset.use_reference_axis))(o, k)
    indices, counts = jax.vmap(lambda a: voxel_query.voxel_query(a, preset))(aligned)
    return st.spun_coordinates(aligned, indices, counts, preset)

  def network(s, x, y, z):
    return nnx.merge(graphdef, s).from_coordinates(x, y, z, precision=precision)

  def end_to_end(s, o, k):
    return network(s, *transformer(o, k))

  # Peak memory of what describe runs (end to end, one program) before anything else is compiled:
  # the vmap variant holds every patch's bit masks at once and would dominate the process's peak.
  jax.block_until_ready(jax.jit(end_to_end, compiler_options=OPTIONS["ynn_off"])(
      state, offsets, keypoints))
  describe_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  coordinates = jax.jit(transformer)(offsets, keypoints)
  fns, stages = {}, {"transformer": (transformer, (offsets, keypoints)),
                     "transformer_vmap": (transformer_vmap, (offsets, keypoints)),
                     "network": (network, (state,) + tuple(coordinates)),
                     "end_to_end": (end_to_end, (state, offsets, keypoints))}
  for option, compiler_options in OPTIONS.items():
    for stage, (fn, args) in stages.items():
      compiled = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
      fns[(stage, option)] = (lambda c=compiled, a=args: jax.block_until_ready(c(*a)))
  times = best_times(fns, repeats)
  row = {"batch": batch, "precision": precision, "backend": jax.default_backend(),
         "peak_rss_mb": describe_peak_mb,
         "xla_flags": os.environ.get("XLA_FLAGS", "")}
  for (stage, option), t in times.items():
    row[f"{stage}/{option}"] = batch / t
  return row


def matmul_gflops(size: int = 4096, repeats: int = 5) -> float:
  """Float32 matmul rate (best of `repeats`, XLA's default options)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
  mm = jax.jit(lambda x, y: x @ y)
  t = best_times({"mm": lambda: mm(a, b).block_until_ready()}, repeats)["mm"]
  return 2 * size**3 / t / 1e9


def cpu_description() -> str:
  """The CPU model and the vector/matrix extensions that decide XLA:CPU's speed here.

  Figures from different machines are not comparable: AMX (bfloat16 matrix tiles, Intel
  Sapphire Rapids and later) is what makes bfloat16 dots fast on CPU, and AVX-512 doubles the
  float32 vector width of AVX2. Reads /proc/cpuinfo (Linux); elsewhere says it does not know.
  """
  try:
    text = pathlib.Path("/proc/cpuinfo").read_text()
  except OSError:
    return "CPU: unknown (no /proc/cpuinfo)"
  fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
  fields = {k.strip(): v.strip() for k, v in fields.items()}
  flags = set(fields.get("flags", "").split())
  wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
  present = [f for f in wanted if f in flags]
  absent = [f for f in wanted if f not in flags]
  return (f"CPU: {fields.get('model name', 'unknown')}; has {', '.join(present) or 'none'}; "
          f"lacks {', '.join(absent) or 'none'}")


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch_sizes", default="1,8,32")
  parser.add_argument("--precisions", default="float32,bfloat16")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--single", help=argparse.SUPPRESS)  # child process mode: batch,precision
  args = parser.parse_args()
  if args.single:
    batch, precision = args.single.split(",")
    print(json.dumps(measure(int(batch), precision, args.repeats)))
    return
  rows, loads = [], [os.getloadavg()[0]]
  path = [str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(path))
  for precision in args.precisions.split(","):
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
      # A fresh process per row, so that peak memory belongs to that batch size alone.
      out = subprocess.run([sys.executable, __file__, "--single", f"{batch},{precision}",
                            "--repeats", str(args.repeats)], capture_output=True, text=True,
                           check=True, env=env)
      rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
      loads.append(os.getloadavg()[0])
  print(cpu_description())
  print(f"backend: {rows[0]['backend']}   XLA_FLAGS={rows[0]['xla_flags']!r}   "
        f"load average (1 min) during the run: {min(loads):.1f}-{max(loads):.1f} on "
        f"{os.cpu_count()} CPUs")
  print("patches/s, best of interleaved runs; 'defaults' = XLA's default options, 'ynn_off' = "
        "YNNPACK fusions off")
  print(f"{'precision':>9} {'batch':>5} {'options':>8} {'transformer':>11} {'(vmap)':>7} "
        f"{'network':>8} {'end-to-end':>10} {'net GFLOP/s':>11} {'peak RSS MB':>11}")
  for r in rows:
    for option in OPTIONS:
      print(f"{r['precision']:>9} {r['batch']:>5} {option:>8} {r[f'transformer/{option}']:>11.1f}"
            f" {r[f'transformer_vmap/{option}']:>7.1f} {r[f'network/{option}']:>8.1f}"
            f" {r[f'end_to_end/{option}']:>10.1f}"
            f" {NETWORK_GFLOP_PER_PATCH * r[f'network/{option}']:>11.1f} {r['peak_rss_mb']:>11.0f}")
  for precision in args.precisions.split(","):
    mine = [r for r in rows if r["precision"] == precision]
    if len(mine) > 1:
      growth = ((mine[-1]["peak_rss_mb"] - mine[0]["peak_rss_mb"]) /
                (mine[-1]["batch"] - mine[0]["batch"]))
      print(f"{precision}: peak memory growth per patch in a batch: {growth:.1f} MB")
  print(f"float32 matmul 4096^3: {matmul_gflops():.1f} GFLOP/s   load average now: "
        f"{os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
