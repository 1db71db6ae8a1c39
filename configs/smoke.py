r"""A tiny SpinNet that trains in a few minutes on 2 CPU cores: what the tests and CI run.

Command:

  python train.py --config configs/smoke.py

Data: the 2.5 cm 3DMatch fragments in ../shared/data (or $SPINNET_JAX_SHARED/data), five scenes
for training and sun3d-hotel_umd-maryland_hotel1 held out for validation; without them, the
embedded synthetic rooms. Grid 9 x 16 x 16 with 8 points per voxel and 256 points per patch.
Empty voxels are zeros (not the published model's quirk, which fills them with a random patch
point: noise that a grid this sparse is mostly made of), and the learning rate is 3e-3.
Elevation needs more than 8 rings: the last convolution (kernel 2, dilation 16) reaches 8 rings
up and down, so with K <= 8 it would see only zero padding (Preset refuses such grids).
These fragments are 3DMatch *test* scenes: this trains a smoke test, not a model to benchmark.
Expected (measured on the 2-core CPU; `python benchmarks/training/smoke_heldout.py --out DIR` reruns
it): 200 steps; the training loss (mean over each 20-step log window) falls from 1.339 at step 1 to
1.291 at step 200 and the hardest-pair accuracy from 0.06 to 0.57. On the held-out scene the best
checkpoint (step 200) reaches a validation hardest-pair accuracy of 0.50, and FMR 0.375 on its 8
pairs (500 keypoints) against 0.125 for the random initialisation. 9 minutes measured while an
evaluation shared the two cores (about 4 with the cores to itself).

Without ../shared (a user's checkout) it trains on the embedded synthetic rooms 7000-7003 (16
fragments, 19 pairs) and validates on room 1007000 (5 pairs); `python evaluate.py` scores rooms 0
and 1, so `python evaluate.py --model runs/smoke` is held out. Measured with
SPINNET_JAX_SHARED=/nonexistent: the training loss (20-step windows) falls from 1.340 at step 1
to 1.235 at step 200 and the hardest-pair accuracy rises from 0.19 to about 0.6 (0.60-0.68 over
the last three windows); validation loss 1.272 (step 50) -> 1.186 (step 200, the best
checkpoint), validation accuracy 0.70 -> 0.75; `python evaluate.py --model runs/smoke
--descriptor spinnet` then gave FMR 16.7 %, IR 4.0 %, RR 50 % on the 6 default pairs, RR with
open3d's RANSAC, which the package no longer uses (not re-measured with
spinnet_jax.registration.ransac; the released 3DMatch weights on the same pairs: FMR 100 %, IR
13.7 %, RR 83.3 % with it, seed 0). It took 80 minutes on a 2-core machine that four other jobs
kept at load average 15-24 (the steps are the same size as with the real fragments, so the 4-9
minutes above should hold on idle cores; not measured on idle cores here).
"""

import os
import pathlib

from spinnet_jax.descriptor import presets
from spinnet_jax.training import defaults as base

_REPO = pathlib.Path(__file__).resolve().parent.parent
_FRAGMENTS = "data/3dmatch/fragments_2p5cm"
_VAL_SCENE = "sun3d-hotel_umd-maryland_hotel1"
SYNTHETIC_SEED = 7


def _shared_fragments() -> pathlib.Path:
  shared = pathlib.Path(os.environ.get("SPINNET_JAX_SHARED", _REPO.parent / "shared"))
  return shared / _FRAGMENTS


def get_config():
  config = base.default_config("3dmatch")
  config.name = "smoke"
  config.preset = base.preset_config(presets.get_preset("3dmatch").replace(
      name="smoke", elevation_rings=16, azimuth_sectors=16, points_per_voxel=8,
      points_per_patch=256, voxel_radius=0.06, empty_voxel="zeros"))
  root = _shared_fragments()
  if root.is_dir():
    scenes = sorted(p.name for p in root.iterdir() if p.is_dir())
    config.data.dataset = "3dmatch"
    config.data.root = str(root)
    config.data.train_scenes = tuple(s for s in scenes if s != _VAL_SCENE)
    config.data.val_scenes = (_VAL_SCENE,)
  else:
    # The embedded rooms of seed s are rooms s*1000 + i, and `evaluate.py`'s default benchmark is
    # rooms 0 and 1 (seed 0): this seed trains on rooms 7000-7003 and validates on 1007000, which
    # no default evaluation uses, so `python evaluate.py --model runs/smoke` is held out.
    config.data.dataset = "synthetic"
    config.seed = SYNTHETIC_SEED
  config.batch_size = 16
  # Two anchors from each of 8 pairs: anchors of one pair are often near-duplicates (one wall),
  # which makes poor negatives for a batch this small.
  config.data.pairs_per_batch = 8
  config.num_train_steps = 200
  config.optim.learning_rate = 3e-3
  config.optim.schedule = "staircase"
  config.optim.decay_every_epochs = 20
  config.eval.num_batches = 4
  config.log_every_steps = 20
  config.checkpoint_every_steps = 50
  # Validated at every checkpoint (the figures above were measured so), not once per epoch.
  config.eval.every_steps = 50
  return config
