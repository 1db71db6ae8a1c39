"""Cuts the self-check's golden (spinnet_jax/selfcheck_data/selfcheck_golden.npz) from ../shared.

  python benchmarks/descriptor/make_selfcheck_golden.py [--shared ../shared]

Takes a few patches of the official model's reference outputs (../shared/golden, whose README
says how they were made: the official SpinNet code at QingyongHu/SpinNet@5581e7d, the released
weights, PyTorch 2.13 CPU float32) and stores them with their reference descriptors and where
they came from. The patches chosen are the 3DMatch file's 0 (dense), 1 (sparse: 1852 neighbours,
the repeat-padding branch), 2 and 3, and the KITTI file's 0, 2 (5003 neighbours) and 5 (15
neighbours); the 3DMatch file's patch 4 is left out on purpose: its reference axis sits where a
different float32 eigensolver moves points across voxel boundaries (golden/README.md), so its
descriptor differs by 4e-4 from ours, which says nothing about an installation.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
CHOSEN = {"3dmatch": [0, 1, 2, 3], "kitti": [0, 2, 5]}
OUT = REPO / "spinnet_jax" / "selfcheck_data" / "selfcheck_golden.npz"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--shared", default=str(REPO.parent / "shared"))
  args = parser.parse_args()
  arrays = {}
  for name, rows in CHOSEN.items():
    path = pathlib.Path(args.shared) / "golden" / f"spinnet_{name}_golden.npz"
    with np.load(path) as g:
      arrays[f"{name}_patches"] = g["patches"][rows]
      arrays[f"{name}_descriptor"] = g["descriptor"][rows]
      arrays[f"{name}_num_neighbors"] = g["num_neighbors"][rows]
      arrays[f"{name}_rows"] = np.asarray(rows, np.int64)
      arrays[f"{name}_weights"] = g["weights"]
      arrays[f"{name}_source_fragment"] = g["source_fragment"]
      arrays[f"{name}_source"] = np.asarray(
          f"shared/golden/spinnet_{name}_golden.npz, patches {rows} (reference outputs of the "
          f"official SpinNet code, QingyongHu/SpinNet@5581e7d184bc3b4d525d5b5e58777ea04dfdc9ab, "
          f"with {g['weights']}, PyTorch {g['torch_version']} CPU float32); cloud: "
          f"{g['source_fragment']}")
  OUT.parent.mkdir(parents=True, exist_ok=True)
  np.savez_compressed(OUT, **arrays)
  print(f"wrote {OUT} ({OUT.stat().st_size / 1e6:.3f} MB)")


if __name__ == "__main__":
  main()
