"""How far fine-tuning the released 3DMatch weights moves the golden descriptors, step by step.

Trains `configs/3dmatch.py` with `init_from=3dmatch` for a few steps at a tiny learning rate on
the real 3DMatch fragments staged in ../shared/data (2.5 cm voxels), checkpointing every step,
and prints for each step the cosine similarity (mean and minimum over the 48 golden patches)
between the descriptors of that checkpoint and those of the released weights. Three runs:

  frozen BatchNorm, lr 1e-7   (config.freeze_batch_stats=True: what fine-tuning should use)
  training BatchNorm, lr 1e-7 (batch statistics, running averages updated: the published trainer)
  training BatchNorm, lr 0    (no weight change at all: isolates the running-average drift)

Run:  python benchmarks/training/finetune_drift.py [--steps 3] [--batch_size 8]
Needs ../shared (weights, golden patches, fragments) and a few minutes per run on 2 cores.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"


def _run(steps: int, batch_size: int, learning_rate: float, freeze: bool, workdir: pathlib.Path):
  from spinnet_jax.training import loop  # pylint: disable=g-import-not-at-top
  spec = importlib.util.spec_from_file_location("config_3dmatch", ROOT / "configs/3dmatch.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config()
  config.init_from = "3dmatch"
  config.freeze_batch_stats = freeze
  config.data.root = str(SHARED / "data/3dmatch/fragments_2p5cm")
  config.data.train_scenes = ("7-scenes-redkitchen",)
  config.data.val_scenes = ("sun3d-hotel_umd-maryland_hotel1",)
  config.data.pairs_per_batch = 2
  config.data.cache_dir = str(workdir.parent / "overlap")
  config.batch_size = batch_size
  config.optim.learning_rate = learning_rate
  config.num_train_steps = steps
  config.checkpoint_every_steps = 1
  config.keep_checkpoints = steps + 1
  config.eval.num_batches = 1
  loop.train_and_evaluate(config, workdir)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--steps", type=int, default=3)
  parser.add_argument("--batch_size", type=int, default=8)
  args = parser.parse_args()
  import numpy as np  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      checkpoints, model as model_lib)

  with np.load(SHARED / "golden/spinnet_3dmatch_golden.npz") as golden:
    patches = golden["patches"]
  reference = spinnet_jax.describe_patches(patches, model="3dmatch")
  runs = (("frozen BatchNorm, lr 1e-7", 1e-7, True), ("training BatchNorm, lr 1e-7", 1e-7, False),
          ("training BatchNorm, lr 0", 0.0, False))
  results = []
  with tempfile.TemporaryDirectory() as tmp:
    for i, (label, lr, freeze) in enumerate(runs):
      workdir = pathlib.Path(tmp) / f"run{i}"
      _run(args.steps, args.batch_size, lr, freeze, workdir)
      row = []
      for step in range(1, args.steps + 1):
        model = model_lib.restore_model(workdir / checkpoints.CHECKPOINT_SUBDIR / str(step))
        cos = np.sum(spinnet_jax.describe_patches(patches, model=model) * reference, axis=1)
        row.append((step, float(cos.mean()), float(cos.min())))
      results.append((label, row))
  print(f"cosine similarity to the released weights' descriptors on the 48 golden 3DMatch patches "
        f"(batch {args.batch_size}):")
  for label, row in results:
    cells = "  ".join(f"step {s}: mean {m:.6f} min {n:.6f}" for s, m, n in row)
    print(f"  {label:28s} {cells}")


if __name__ == "__main__":
  main()
