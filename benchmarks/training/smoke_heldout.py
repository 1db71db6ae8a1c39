"""Trains `configs/smoke.py` and compares it with its random initialisation on held-out data.

1. `python train.py --config configs/smoke.py --workdir <out>/run` (timed), then the training
   loss at the first and last log step and the best checkpoint's validation metrics;
2. the random initialisation (same seed, same geometry) saved as a model directory;
3. `evaluate.py --dataset 3dmatch` restricted to the held-out scene for both models (the staged
   fragments of ../shared/data laid out in SpinNet's layout): FMR and inlier ratio.

Run:  python benchmarks/training/smoke_heldout.py --out /tmp/smoke_heldout [--num_keypoints 500]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "3dmatch"
HELD_OUT = "sun3d-hotel_umd-maryland_hotel1"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--num_keypoints", type=int, default=500)
  args = parser.parse_args()
  sys.path.insert(0, str(ROOT))
  from flax import nnx  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      checkpoints, model, network)
  from spinnet_jax.datasets import threedmatch  # pylint: disable=g-import-not-at-top
  from spinnet_jax.training import loop  # pylint: disable=g-import-not-at-top

  run = args.out / "run"
  start = time.time()
  subprocess.run([sys.executable, str(ROOT / "train.py"), "--config",
                  str(ROOT / "configs/smoke.py"), "--workdir", str(run)], check=True)
  minutes = (time.time() - start) / 60
  rows = [json.loads(line) for line in (run / loop.METRICS_FILE).read_text().splitlines()]
  train_rows = [r for r in rows if "loss" in r]
  best = checkpoints.best_step(run)
  best_val = [r for r in rows if r.get("step") == best and "val_loss" in r][-1]

  trained = model.restore_model(run)
  random_net = network.SpinNet(rngs=nnx.Rngs(0))  # the smoke config's seed
  random_net.eval()
  random_dir = checkpoints.save_model(
      model.SpinNetModel(random_net, trained.preset, "random initialisation (seed 0)"),
      args.out / "random_init", overwrite=True)

  layout = threedmatch.layout_from_predator(DATA / "fragments_2p5cm", DATA / "benchmarks",
                                            args.out / "layout")
  fmr = {}
  for label, path in (("trained", run), ("random", random_dir)):
    output = args.out / f"heldout_{label}.json"
    subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--dataset", "3dmatch",
                    "--data_dir", str(layout), "--scenes", HELD_OUT, "--model", str(path),
                    "--num_keypoints", str(args.num_keypoints), "--noregister", "--descriptor",
                    "spinnet", "--output",
                    str(output)], check=True)
    fmr[label] = json.loads(output.read_text())
  print(f"smoke training: {minutes:.1f} min; loss {train_rows[0]['loss']:.3f} (step "
        f"{train_rows[0]['step']}) -> {train_rows[-1]['loss']:.3f} (step {train_rows[-1]['step']});"
        f" accuracy {train_rows[0]['accuracy']:.3f} -> {train_rows[-1]['accuracy']:.3f}")
  print(f"best checkpoint step {best}: validation loss {best_val['val_loss']:.4f}, hardest-pair "
        f"accuracy {best_val['val_accuracy']:.3f}")
  for label, results in fmr.items():
    overall = results["overall"]
    print(f"held-out {HELD_OUT} ({label}): FMR {overall['FMR']:.3f}, IR {overall['IR']:.3f} "
          f"over {overall['pairs']} pairs")


if __name__ == "__main__":
  main()
