r"""SpinNet on 3DMatch with the published settings (SPEC.md section 4).

Command (the 3DMatch training fragments, one folder per scene, as in the official split):

  python train.py --config configs/3dmatch.py --config.data.root=/data/3DMatch/train

Expected: 20 epochs of hardest-in-batch contrastive training at batch 76 (one epoch visits every
pair with more than 30% overlap once, 19 anchors from each of 4 pairs per batch); the best
checkpoint (lowest validation loss) should approach the published FMR of 97.6% on the benchmark
(`python evaluate.py --dataset 3dmatch --model runs/3dmatch`; not yet measured with this code:
that needs the 3DMatch training set and a GPU). The schedule printed
at start-up is "reference schedule over 20 epochs: epoch 0: 1.000e-03; epochs 1-5: 5.000e-04;
epochs 6-10: 2.500e-04; epochs 11-15: 1.250e-04; epochs 16-19: 6.250e-05".
Fine-tune the released weights instead with --config.init_from=3dmatch, usually with
--config.freeze_batch_stats=True: the released BatchNorm statistics then stay those of 3DMatch
(`python benchmarks/finetune_drift.py` measures the difference: at lr 1e-7 on the staged 2.5 cm
fragments the golden descriptors keep cosine 1.000000 for 3 steps when frozen, and 0.983, 0.973,
0.974 when the running averages follow the new data, exactly as at lr 0).
"""

from spinnet_jax.training import configs as base
from spinnet_jax.training import splits


def get_config():
  config = base.default_config("3dmatch")
  config.data.dataset = "3dmatch"
  config.data.train_scenes = splits.THREEDMATCH_TRAIN_SCENES
  config.data.val_scenes = splits.THREEDMATCH_VAL_SCENES
  config.data.rotation = "so3"
  config.batch_size = 76
  config.optim.decay_every_epochs = 5
  return config
