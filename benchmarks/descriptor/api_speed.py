"""Patches/s of `describe` against the user's own jit and vmap, and against JAX-before-import.

Two measurements on a real 3DMatch fragment (../shared/data), 3dmatch preset, released weights:
  * import order: a fresh process that imports spinnet_jax first, and one that runs a jnp op
    before importing it (what a notebook does), each timing `describe`; the ratio should be ~1,
    since the package sets its XLA options per executable instead of editing XLA_FLAGS.
  * in one process, interleaved rounds of `describe`, `jax.jit(make_describe_fn(...))` and
    `jax.jit(jax.vmap(make_describe_fn(...)))` over 4 clouds; patches/s and the ratios to
    `describe`. The user's own jit compiles with XLA's default options, not ours.
Best of `--rounds` timed calls after one warm-up call each; the load average is printed too.

Run:  python benchmarks/descriptor/api_speed.py [--keypoints 32] [--rounds 3] [--skip_import_order]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # this checkout's spinnet_jax, not an installed copy
FRAGMENTS = ROOT.parent / "shared" / "data" / "3dmatch" / "fragments_2p5cm" / "7-scenes-redkitchen"


def _clouds(count: int):
  """`count` clouds of one size (vmap needs one shape): random subsets of the shared fragments."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  from spinnet_jax import io  # pylint: disable=g-import-not-at-top
  fragments = [io.read_point_cloud(FRAGMENTS / f"cloud_bin_{i}.npz") for i in (0, 1, 21)]
  size = min(len(c) for c in fragments)
  rng = np.random.default_rng(0)
  return [c[np.sort(rng.choice(len(c), size, replace=False))]
          for c in (fragments[i % len(fragments)] for i in range(count))]


def _best(fn, rounds: int) -> float:
  fn()  # compile and warm up
  times = []
  for _ in range(rounds):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return min(times)


def describe_rate(keypoints: int, rounds: int, jax_first: bool) -> float:
  """Patches/s of `describe` in this process (child mode of the import-order measurement)."""
  if jax_first:
    import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
    jnp.ones(8).sum().block_until_ready()
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  cloud = _clouds(1)[0]
  kp = cloud[:: len(cloud) // keypoints][:keypoints]
  return keypoints / _best(lambda: spinnet_jax.describe(cloud, kp, model="3dmatch"), rounds)


def in_process(keypoints: int, rounds: int, clouds: int = 4) -> dict:
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  data = _clouds(clouds)
  kps = [c[:: len(c) // keypoints][:keypoints] for c in data]
  points32 = jnp.asarray(np.stack(data), jnp.float32)
  kps32 = jnp.asarray(np.stack(kps), jnp.float32)
  key = jax.random.key(0)
  fn = spinnet_jax.make_describe_fn("3dmatch")
  jitted = jax.jit(fn)
  batched = jax.jit(jax.vmap(fn, in_axes=(0, 0, None)))
  applied = jax.jit(fn.apply)
  runs = {
      "describe": (lambda: spinnet_jax.describe(data[0], kps[0], model="3dmatch"), keypoints),
      "jit(make_describe_fn)": (
          lambda: jitted(points32[0], kps32[0], key).block_until_ready(), keypoints),
      "jit(fn.apply), weights as argument": (
          lambda: applied(fn.params, points32[0], kps32[0], key).block_until_ready(), keypoints),
      f"jit(vmap(make_describe_fn)) over {clouds} clouds": (
          lambda: batched(points32, kps32, key).block_until_ready(), clouds * keypoints),
  }
  best = {name: float("inf") for name in runs}
  for name, (call, _) in runs.items():
    call()  # compile everything before any timing
  for _ in range(rounds):  # interleaved, so that load from other jobs hits all alike
    for name, (call, _) in runs.items():
      start = time.perf_counter()
      call()
      best[name] = min(best[name], time.perf_counter() - start)
  return {name: runs[name][1] / best[name] for name in runs}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--keypoints", type=int, default=32)
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--skip_import_order", action="store_true")
  parser.add_argument("--child", choices=["normal", "jax_first"], help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.child:
    print(json.dumps(describe_rate(args.keypoints, args.rounds, args.child == "jax_first")))
    return
  print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; "
        f"{args.keypoints} keypoints, best of {args.rounds}")
  if not args.skip_import_order:
    rates = {"normal": [], "jax_first": []}
    for _ in range(2):  # alternate the two orders, fresh processes each
      for order in rates:
        out = subprocess.run([sys.executable, __file__, "--child", order, "--keypoints",
                              str(args.keypoints), "--rounds", str(args.rounds)],
                             capture_output=True, text=True, check=True, cwd=ROOT)
        rates[order].append(json.loads(out.stdout.strip().splitlines()[-1]))
    normal, first = max(rates["normal"]), max(rates["jax_first"])
    print(f"describe, import spinnet_jax first: {normal:.2f} patches/s; jnp op first: "
          f"{first:.2f} patches/s; ratio {first / normal:.2f}")
  rates = in_process(args.keypoints, args.rounds)
  base = rates["describe"]
  for name, rate in rates.items():
    print(f"{name:<45} {rate:7.2f} patches/s  {rate / base:5.2f}x describe")
  print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
