r"""SpinNet on KITTI odometry with the published settings (docs/model.md section 4, `KITTI/Train`).

Command (the KITTI odometry layout: sequences/<seq>/velodyne/*.bin, poses/<seq>.txt, and
ideally icp/<seq>_<t0>_<t1>.npy with ICP-refined ground truth):

  python train.py --config configs/kitti.py --config.data.root=/data/kitti

Matches the official KITTI trainer: batch 60; 10 anchor/positive patches per pair of scans
(`num_patches = 10`), fixed for the run, batches drawn from shuffled pools of pairs exactly as the
3DMatch trainer draws them (see configs/3dmatch.py), so a batch spans about 60 pairs; 20 epochs
over sequences 0-5 (validation 6-7); the 3DMatch trainer's loss and optimiser; the learning rate
halved after epochs 0, 7 and 14 ("reference schedule over 20 epochs: epoch 0: 1.000e-03; epochs
1-7: 5.000e-04; epochs 8-14: 2.500e-04; epochs 15-19: 1.250e-04"). Patches are cut from scans
shuffled once (`patches.scan_order`), as the KITTI scripts do.
Does not match: the pool size of the released KITTI patch files is not published (we use the
3DMatch files' 2000 pairs); positives are the scan points within 0.3 m of the anchor under the
ground truth and the positive scan is rotated about the vertical axis (our choices: the patch
generation script is not published); patches stream from the raw scans. On a small machine
`--config.data.batch_mode=pairs` (6 pairs per batch, 10 anchors each) loads far fewer scans.

Expected: the best checkpoint should approach the published 99.1% registration success on the
test pairs (`python evaluate.py --dataset kitti --model runs/kitti`; not yet measured with this
code).
"""

from spinnet_jax.training import defaults as base
from spinnet_jax.training import splits


def get_config():
  config = base.default_config("kitti")
  config.data.dataset = "kitti"
  config.data.train_sequences = splits.KITTI_TRAIN_SEQUENCES
  config.data.val_sequences = splits.KITTI_VAL_SEQUENCES
  # Positives are rotated about the vertical axis only: LiDAR scans stay upright.
  config.data.rotation = "z"
  # The ground-truth correspondence radius scales with the data (scans are sparse, R = 2 m).
  config.data.positive_radius = 0.3
  config.data.batch_mode = "pool"
  config.data.anchors_per_pair = 10
  config.data.pool_pairs = 2000
  config.data.pairs_per_batch = 6
  config.batch_size = 60
  config.optim.decay_every_epochs = 7
  return config
