"""The default training configuration every `configs/*.py` file starts from.

All durations are in epochs (or an explicit step count) and are turned into optimiser steps in
one place, `inputs.training_duration`. An epoch visits every training pair once. With
data.batch_mode 'pairs' it has ceil(num_train_pairs / data.pairs_per_batch) steps, each drawing
batch_size / pairs_per_batch anchors from each of its pairs; with 'pool' (the published trainer)
num_train_pairs * data.anchors_per_pair // batch_size steps of patches mixed across pairs.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from spinnet_jax.descriptor import presets


def preset_config(preset: presets.Preset) -> ml_collections.ConfigDict:
  """A preset as a config block, so `--config.preset.points_per_patch=512` works."""
  return ml_collections.ConfigDict(dataclasses.asdict(preset))


def default_config(preset_name: str) -> ml_collections.ConfigDict:
  """The published training settings (docs/model.md section 4) around the geometry of
  `preset_name`."""
  config = ml_collections.ConfigDict()
  config.name = preset_name
  config.seed = 0
  config.preset = preset_config(presets.get_preset(preset_name))
  # '' trains from a random initialisation; '3dmatch', 'kitti' or a path fine-tunes those weights.
  config.init_from = ""
  # True: BatchNorm layers keep their running averages fixed and normalise with them, as at
  # inference (usual when fine-tuning: the released statistics stay those of 3DMatch).
  # False: BatchNorm uses batch statistics and updates its averages (the published trainer).
  config.freeze_batch_stats = False

  config.batch_size = 76
  config.num_epochs = 20
  config.num_train_steps = -1   # > 0 overrides num_epochs
  config.steps_per_epoch = -1   # > 0 overrides one pass over the training pairs

  config.data = ml_collections.ConfigDict(dict(
      dataset="3dmatch",        # '3dmatch' | 'kitti' | 'synthetic'
      # 3dmatch only: 'fragments' (<root>/<scene>/cloud_bin_<i>.ply with a pose each),
      # 'spinnet_patches' (the released patch pickles: <root>/train/, <root>/val/) or 'predator'
      # (GeoTransformer's data/3DMatch, or Predator's data folder with `metadata`).
      format="fragments",
      root="",
      metadata="",              # predator format: Predator's train_info.pkl (val_info.pkl beside)
      train_scenes=(), val_scenes=(),            # 3dmatch
      train_sequences=(), val_sequences=(),      # kitti
      synthetic_train_scenes=4, synthetic_val_scenes=1, synthetic_fragments_per_scene=4,
      min_overlap=0.3,          # pairs with more overlap than this are trained on
      overlap_radius=0.03,      # metres; the published cal_overlap.py voxel and match radius
      positive_radius=0.03,     # metres; anchor-to-ground-truth-point distance accepted
      # 'pool': the published trainer's batches (anchors_per_pair fixed anchors per pair, pools
      # of pool_pairs pairs shuffled, a batch spans ~batch_size pairs); 'pairs': pairs_per_batch
      # pairs per batch with fresh anchors (far fewer fragment loads per batch).
      batch_mode="pairs", anchors_per_pair=20, pool_pairs=2000,
      pairs_per_batch=4,
      rotation="so3",           # random rotation of the positive fragment: 'so3' | 'z' | 'none'
      cache_dir="",             # overlap cache; '' means $SPINNET_JAX_HOME/overlap
      max_train_pairs=-1, max_val_pairs=-1,      # > 0 keeps only the first pairs
      prefetch=2,               # batches built ahead on a background thread
  ))
  config.loss = ml_collections.ConfigDict(dict(positive_margin=0.1, negative_margin=1.4))
  config.optim = ml_collections.ConfigDict(dict(
      learning_rate=1e-3, b1=0.9, b2=0.999, eps=1e-8, weight_decay=1e-6,
      schedule="reference", decay_factor=0.5, decay_every_epochs=5))

  config.log_every_steps = 50
  config.checkpoint_every_steps = -1   # -1: every half epoch (the published snapshot interval)
  # Validation, and so the choice of the best checkpoint, runs every eval.every_steps (-1: once
  # per epoch, as the published trainer evaluates) and at the last step.
  config.keep_checkpoints = 3          # the latest few; the best by validation loss is kept too
  # Resuming a workdir on other data (other training or validation pairs than its checkpoint's:
  # another pairs_sha256 or pair count; the same pairs under another data.root are the same data)
  # is refused, since the pair count sets the epoch length and so the learning-rate schedule and
  # the batch stream. True continues anyway, with a warning, and the checkpoints from then on
  # record the switch (the step and the previous data) in their data manifest (data_switches).
  config.resume_on_other_data = False
  # Validation batches: -1 is one pass over the validation pairs; the draws are fixed (seeded).
  config.eval = ml_collections.ConfigDict(dict(num_batches=-1, seed_offset=1, every_steps=-1))
  return config
