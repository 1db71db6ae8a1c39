r"""SpinNet on 3DMatch with the published settings (docs/model.md section 4, `ThreeDMatch/Train`).

Commands, by the form the training data comes in (`--config.data.format`):

  python train.py --config configs/3dmatch.py --config.data.root=/data/3DMatch/train
      # 'fragments' (default): <root>/<scene>/cloud_bin_<i>.ply with cloud_bin_<i>.info.txt
  python train.py --config configs/3dmatch.py --config.data.format=spinnet_patches \
      --config.data.root=/data/3DMatch/patches   # SpinNet's released train/ and val/ pickles
  python train.py --config configs/3dmatch.py --config.data.format=predator \
      --config.data.root=/data/GeoTransformer/data/3DMatch   # or Predator's data/indoor with
      # --config.data.metadata=<configs/indoor/train_info.pkl>

Matches the official trainer (`train.py`, `trainer.py`, `dataset.py`, `loss/desc_loss.py`):
batch 76; 20 anchor/positive patches per fragment pair with more than 30% overlap, fixed for the
whole run (the published patches are generated once, offline); pairs grouped in pools of 2000 in
data-set order (the released patch files hold 40,000 patches each), each pool shuffled and served
76 patches at a time with the leftovers joining the next pool, so a training batch spans about 75
pairs (a validation batch, unshuffled, 4 or 5); an epoch is pairs x 20 // 76 batches;
hardest-in-batch contrastive loss with margins 0.1 / 1.4 and no safe radius (the published
ContrastiveLoss takes one but never uses it); Adam 1e-3, betas 0.9/0.999, weight decay 1e-6
(torch's, added to the gradient); the learning rate halved after epochs 0, 5, 10 and 15;
validation once per epoch (`evaluate_interval = 1`) choosing the checkpoint with the lowest
validation loss, snapshots every half epoch. The schedule printed at start-up is "reference
schedule over 20 epochs: epoch 0: 1.000e-03; epochs 1-5: 5.000e-04; epochs 6-10: 2.500e-04;
epochs 11-15: 1.250e-04; epochs 16-19: 6.250e-05". With format=spinnet_patches the patches are
the released files themselves, served in the official loader's order (files by index, each a
shuffled pool, leftovers carried); the pose stored with each patch is discarded, as the trainer
discards it. `benchmarks/training/train_step_parity.py` holds the step to three official steps.

Does not match: with format=fragments or predator, patches are cut from the fragments as training
streams (seeded, so the same every time a pair is drawn) rather than read from the released
patch files, whose generation script is not published: how the 20 anchors are chosen (distinct
points of the overlap) and the positive (the target's point nearest the transformed anchor,
within 3 cm, the target fragment turned by one random rotation per pair) are our choices; the
pool shuffles are seeded rather than global (Python's `random.shuffle`). Streaming a batch that
spans ~75 pairs loads up to ~150 fragments, so on a small machine `--config.data.batch_mode=pairs`
(4 pairs per batch, 19 anchors each, fresh draws) is much faster; its batches hold neighbouring
anchors of one pair, which the batch-hard loss then treats as negatives.

Expected: the best checkpoint should approach the published FMR of 97.6% on the benchmark
(`python evaluate.py --dataset 3dmatch --model runs/3dmatch`; not yet measured with this code:
that needs the 3DMatch training set and a GPU).
Fine-tune the released weights instead with --config.init_from=3dmatch, usually with
--config.freeze_batch_stats=True: the released BatchNorm statistics then stay those of 3DMatch
(`python benchmarks/training/finetune_drift.py` measures the difference: at lr 1e-7 on the staged
2.5 cm fragments the golden descriptors keep cosine 1.000000 for 3 steps when frozen, and 0.983,
0.973, 0.974 when the running averages follow the new data, exactly as at lr 0).
"""

from spinnet_jax.training import defaults as base
from spinnet_jax.training import splits


def get_config():
  config = base.default_config("3dmatch")
  config.data.dataset = "3dmatch"
  config.data.train_scenes = splits.THREEDMATCH_TRAIN_SCENES
  config.data.val_scenes = splits.THREEDMATCH_VAL_SCENES
  config.data.rotation = "so3"
  config.data.batch_mode = "pool"
  config.data.anchors_per_pair = 20
  config.data.pool_pairs = 2000
  config.batch_size = 76
  config.optim.decay_every_epochs = 5
  return config
