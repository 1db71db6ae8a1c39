"""Size of an exported describe program, and the time to load and run it in a fresh process.

Exports the 3dmatch model (`spinnet_jax.export`, weights baked in) for a fixed cloud and
keypoint count, writes the serialised artifact, then starts a fresh Python that imports only
jax (it checks that spinnet_jax is not imported), deserialises the file and calls it twice on a
real 3DMatch fragment (the first call compiles the StableHLO for this machine). Prints the
export time, the artifact size, the fresh process's import / deserialise / first call / second
call times, the cosine to `spinnet_jax.describe` on the same input, and the load average.

Run:  python benchmarks/descriptor/export_artifact.py [--num_points 20000] [--num_keypoints 64]
                                           [--platforms cpu,cuda]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
FRAGMENT = ROOT.parent / "shared/data/3dmatch/fragments_2p5cm/7-scenes-redkitchen/cloud_bin_0.npz"

_FRESH = """
import sys, time, json
t0 = time.perf_counter()
import jax, numpy as np
t1 = time.perf_counter()
with open(sys.argv[1], "rb") as f:
  exported = jax.export.deserialize(bytearray(f.read()))
t2 = time.perf_counter()
data = np.load(sys.argv[2])
points, keypoints = jax.numpy.asarray(data["points"]), jax.numpy.asarray(data["keypoints"])
key = jax.random.key(0)
out = np.asarray(exported.call(points, keypoints, key))
t3 = time.perf_counter()
out = np.asarray(exported.call(points, keypoints, key))
t4 = time.perf_counter()
np.save(sys.argv[3], out)
assert "spinnet_jax" not in sys.modules
print(json.dumps(dict(import_jax_s=t1 - t0, deserialize_s=t2 - t1, first_call_s=t3 - t2,
                      second_call_s=t4 - t3)))
"""


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--num_points", type=int, default=20000)
  parser.add_argument("--num_keypoints", type=int, default=64)
  parser.add_argument("--platforms", default="cpu,cuda")
  args = parser.parse_args()
  import numpy as np  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax import io  # pylint: disable=g-import-not-at-top

  cloud = io.read_point_cloud(FRAGMENT).astype(np.float32)
  rng = np.random.default_rng(0)
  points = cloud[rng.choice(len(cloud), min(args.num_points, len(cloud)), replace=False)]
  keypoints = points[rng.choice(len(points), args.num_keypoints, replace=False)]
  platforms = tuple(args.platforms.split(","))
  start = time.perf_counter()
  exported = spinnet_jax.export("3dmatch", num_points=len(points),
                                num_keypoints=args.num_keypoints, platforms=platforms)
  blob = exported.serialize()
  export_s = time.perf_counter() - start
  with tempfile.TemporaryDirectory() as folder:
    folder = pathlib.Path(folder)
    (folder / "describe.jaxexport").write_bytes(blob)
    np.savez(folder / "input.npz", points=points, keypoints=keypoints)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # jax only
    result = subprocess.run(
        [sys.executable, "-c", _FRESH, str(folder / "describe.jaxexport"),
         str(folder / "input.npz"), str(folder / "out.npy")],
        capture_output=True, text=True, check=True, env=env, cwd=folder)
    fresh = json.loads(result.stdout.strip().splitlines()[-1])
    out = np.load(folder / "out.npy")
  expected = spinnet_jax.describe(points, keypoints, model="3dmatch", key=jax_key())
  cosine = np.sum(out * expected, axis=1) / (np.linalg.norm(out, axis=1) *
                                              np.linalg.norm(expected, axis=1))
  print(f"export ({','.join(platforms)}, {len(points)} points, {args.num_keypoints} keypoints): "
        f"{export_s:.1f} s; artifact {len(blob) / 2**20:.2f} MiB")
  print(f"fresh process: import jax {fresh['import_jax_s']:.2f} s, deserialize "
        f"{fresh['deserialize_s']:.3f} s, first call (compile + run) "
        f"{fresh['first_call_s']:.1f} s, second call {fresh['second_call_s']:.2f} s")
  print(f"cosine to describe: min {cosine.min():.6f}")
  print(f"load average: {open('/proc/loadavg').read().split()[:3]}")


def jax_key():
  import jax  # pylint: disable=g-import-not-at-top
  return jax.random.key(0)


if __name__ == "__main__":
  main()
