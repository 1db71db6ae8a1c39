"""What bfloat16 costs in descriptor quality: cosine to the float32 descriptors on the goldens.

For each golden set (3dmatch, eth, kitti: 48 raw patches each, described with the released weights
of its preset) prints the mean and minimum cosine between the bfloat16 and float32 descriptors of
the same patches, and for reference the float32 descriptors' cosine to the published model's.

Run:  python benchmarks/descriptor/precision_cost.py
Needs ../shared (goldens) and the official weights in the cache.
"""

from __future__ import annotations

import os
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def _cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  return np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


def main() -> None:
  import jax  # pylint: disable=g-import-not-at-top
  from flax import nnx  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      spatial_transformer as st)

  print(f"{'golden':>8} {'bf16 vs f32 mean':>17} {'min':>8} {'f32 vs published min':>21}")
  for name in ("3dmatch", "eth", "kitti"):
    with np.load(ROOT.parent / "shared" / "golden" / f"spinnet_{name}_golden.npz") as f:
      patches, published = f["patches"], f["descriptor"]
    model = spinnet_jax.load_pretrained(name, download=False)
    graphdef, state = nnx.split(model.network)
    preset = model.preset

    def run(precision):
      @jax.jit
      def fn(state, patches):
        keypoints = patches[:, -1]
        coordinates = st.voxel_coordinates(patches - keypoints[:, None], keypoints, preset)
        return nnx.merge(graphdef, state).from_coordinates(*coordinates, precision=precision)
      return np.concatenate([np.asarray(fn(state, patches[i:i + 8]))
                             for i in range(0, len(patches), 8)])

    full, half = run("float32"), run("bfloat16")
    cos, ref = _cosine(full, half), _cosine(full, published)
    print(f"{name:>8} {cos.mean():>17.6f} {cos.min():>8.6f} {ref.min():>21.6f}", flush=True)
  print(f"load average: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
