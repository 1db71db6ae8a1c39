"""The one command to run when a GPU is lent: parity, speed and memory, both precisions, one table.

For float32 and bfloat16 on the default device (a GPU where there is one; the CPU otherwise):
  * parity against the three goldens in ../shared/golden (3dmatch, eth, kitti): the voxel hit
    counts of the device's query path (dense on GPUs, pruned on CPUs) identical to the published
    ones, and the descriptors' min cosine / max |diff| / count within 1e-4 from the raw patches;
  * patches/s of `describe_patches` at several batch sizes, and at the batch the memory rule
    picks (`spinnet_jax.descriptor.device_memory`, with its measured MiB per patch);
  * peak device memory after each run (`memory_stats()['peak_bytes_in_use']`; on a CPU, which
    reports none, the process's peak RSS, marked as such).

Run:  python benchmarks/gpu_check.py [--batch_sizes 16,64,128,256] [--patches 1024]
On a CPU the defaults are small (batches 4,8; 64 patches): it checks that everything runs.
Only figures this prints on a GPU may back a claim of GPU parity or speed in the README.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import time

import jax
import numpy as np

import spinnet_jax
from spinnet_jax.descriptor import device_memory
from spinnet_jax.descriptor import spatial_transformer as st
from spinnet_jax.descriptor import voxel_query

GOLDEN = pathlib.Path(__file__).resolve().parent.parent.parent / "shared" / "golden"


def _peak(device) -> str:
  stats = device.memory_stats() if hasattr(device, "memory_stats") else None
  if stats and "peak_bytes_in_use" in stats:
    return f"{stats['peak_bytes_in_use'] / 2**30:.2f} GiB"
  return f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB RSS"


def parity(name: str, precision: str) -> str:
  with np.load(GOLDEN / f"spinnet_{name}_golden.npz") as f:
    g = {k: f[k] for k in ("patches", "aligned_points", "voxel_hit_count", "descriptor")}
  model = spinnet_jax.load_pretrained(name)
  counts = np.asarray(jax.jit(jax.vmap(lambda a: voxel_query.voxel_query(a, model.preset)[1]))(
      g["aligned_points"]))
  same = int(np.all(counts == g["voxel_hit_count"], axis=1).sum())
  raw = spinnet_jax.describe_patches(g["patches"], model=model, normalize=False,
                                     precision=precision)
  unit = lambda d: d / np.linalg.norm(d, axis=1, keepdims=True)
  cosine = np.sum(unit(raw) * unit(g["descriptor"]), axis=1)
  diff = np.abs(raw - g["descriptor"]).max(axis=1)
  return (f"hits {same}/48, min cos {cosine.min():.6f}, max|d| {diff.max():.1e}, "
          f"1e-4: {int((diff < 1e-4).sum())}/48")


def speed(model, patches: np.ndarray, batch: int, precision: str) -> float:
  spinnet_jax.describe_patches(patches[:batch], model=model, batch_size=batch,
                               precision=precision)  # compile
  start = time.perf_counter()
  spinnet_jax.describe_patches(patches, model=model, batch_size=batch, precision=precision)
  return len(patches) / (time.perf_counter() - start)


def main() -> None:
  on_cpu = jax.default_backend() == "cpu"
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--batch_sizes", default="4,8" if on_cpu else "16,64,128,256")
  parser.add_argument("--patches", type=int, default=64 if on_cpu else 1024)
  parser.add_argument("--precisions", default="float32,bfloat16")
  args = parser.parse_args()
  device = jax.devices()[0]
  print(f"device: {device.device_kind} ({jax.default_backend()}), {jax.local_device_count()} "
        f"local; free memory {device_memory.free_bytes(device)} bytes (None: not reported)")
  model = spinnet_jax.load_pretrained("3dmatch")
  with np.load(GOLDEN / "spinnet_3dmatch_golden.npz") as f:
    golden_patches = f["patches"]
  patches = np.resize(golden_patches, (args.patches,) + golden_patches.shape[1:])
  rows = []
  for precision in args.precisions.split(","):
    checks = {name: parity(name, precision) for name in ("3dmatch", "eth", "kitti")}
    rule = device_memory.network_batch_size(model, precision) if not on_cpu else None
    for name, text in checks.items():
      rows.append((precision, f"parity {name}", text))
    batches = [int(b) for b in args.batch_sizes.split(",")]
    for batch in batches + ([rule] if rule and rule not in batches else []):
      rate = speed(model, patches, batch, precision)
      label = f"batch {batch}" + (" (memory rule)" if batch == rule else "")
      rows.append((precision, label, f"{rate:8.1f} patches/s, peak {_peak(device)}"))
    if on_cpu:
      rows.append((precision, "memory rule", "CPU: fixed batch "
                   f"{spinnet_jax.api.DEFAULT_CPU_BATCH} (the rule applies to accelerators)"))
  print(f"\n{'precision':10} {'check':24} result")
  for precision, check, text in rows:
    print(f"{precision:10} {check:24} {text}")


if __name__ == "__main__":
  main()
