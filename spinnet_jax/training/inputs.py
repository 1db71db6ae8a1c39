"""What a training run reads, from its config: the preset, the pairs, the batches and
the run's length.

`build_datasets` lists the training and validation pairs of `config.data` (3DMatch fragments,
KITTI, the synthetic scenes), `build_batches` turns them, or the released patch files or the
Predator / GeoTransformer layout (`config.data.format`), into seeded batch streams, and
`training_duration` says how many steps an epoch is.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from spinnet_jax.descriptor import presets
from spinnet_jax.errors import InputError
from spinnet_jax.training import data as data_lib
from spinnet_jax.training import fragments as fragments_lib



@dataclasses.dataclass(frozen=True)
class Duration:
  """Every duration of a run, in optimiser steps."""
  steps_per_epoch: int
  total_steps: int
  checkpoint_every: int
  log_every: int
  eval_every: int


def training_duration(config: ml_collections.ConfigDict, pairs_steps_per_epoch: int) -> Duration:
  """Turns the config's epochs / steps into optimiser steps (the one place that does)."""
  steps_per_epoch = config.steps_per_epoch if config.steps_per_epoch > 0 else pairs_steps_per_epoch
  total = (config.num_train_steps if config.num_train_steps > 0
           else config.num_epochs * steps_per_epoch)
  every = (config.checkpoint_every_steps if config.checkpoint_every_steps > 0
           else max(1, steps_per_epoch // 2))
  # Validation (and the choice of the best checkpoint) once per epoch, as the published trainer
  # evaluates (`evaluate_interval = 1` epoch); snapshots every half epoch as it saves them.
  evaluate = config.eval.every_steps if config.eval.every_steps > 0 else steps_per_epoch
  return Duration(steps_per_epoch, total, every, max(1, config.log_every_steps), evaluate)


def preset_from_config(config: ml_collections.ConfigDict) -> presets.Preset:
  return presets.Preset(**config.preset.to_dict())


def build_datasets(config: ml_collections.ConfigDict):
  """(train, validation) `RegistrationDataset`s from `config.data` (errors before any write)."""
  d = config.data
  if d.dataset == "3dmatch" and d.format == "predator":
    from spinnet_jax.training import predator  # pylint: disable=g-import-not-at-top
    if not d.root:
      raise InputError("Set --config.data.root to GeoTransformer's data/3DMatch folder, or to "
                       "Predator's data folder with --config.data.metadata=<train_info.pkl>.")
    make = lambda split: predator.PredatorPairs(d.root, split, metadata=d.metadata,
                                                min_overlap=d.min_overlap, seed=config.seed)
    train, val = make("train"), make("val")
  elif d.dataset == "3dmatch":
    if not d.root:
      raise InputError("Set --config.data.root to the 3DMatch training fragments "
                       "(<root>/<scene>/cloud_bin_<i>.ply with cloud_bin_<i>.info.txt).")
    make = lambda scenes: fragments_lib.ThreeDMatchFragments(
        d.root, scenes, min_overlap=d.min_overlap, overlap_radius=d.overlap_radius,
        cache_dir=d.cache_dir or None, seed=config.seed)
    train, val = make(d.train_scenes), make(d.val_scenes)
  elif d.dataset == "kitti":
    from spinnet_jax.datasets import kitti  # pylint: disable=g-import-not-at-top
    if not d.root:
      raise InputError("Set --config.data.root to the KITTI odometry folder (sequences/, poses/).")
    train = kitti.KITTIOdometry(d.root, sequences=d.train_sequences, seed=config.seed)
    val = kitti.KITTIOdometry(d.root, sequences=d.val_sequences, seed=config.seed)
  elif d.dataset == "synthetic":
    from spinnet_jax.datasets import synthetic  # pylint: disable=g-import-not-at-top
    make = lambda scenes, seed: synthetic.SyntheticIndoor(synthetic.SyntheticConfig(
        num_scenes=scenes, fragments_per_scene=d.synthetic_fragments_per_scene,
        min_overlap=d.min_overlap), seed=seed)
    train = make(d.synthetic_train_scenes, config.seed)
    val = make(d.synthetic_val_scenes, config.seed + 1000)
  else:
    raise InputError(f"Unknown data set {d.dataset!r}; choose '3dmatch', 'kitti' or 'synthetic'.")
  for dataset, limit in ((train, d.max_train_pairs), (val, d.max_val_pairs)):
    if limit > 0:
      dataset.pairs = dataset.pairs[:limit]
  return train, val


DATA_FORMATS = ("fragments", "spinnet_patches", "predator")


def build_batches(config: ml_collections.ConfigDict, preset: presets.Preset):
  """(train batches, validation batches, manifest) from `config.data` (errors before any write).

  Each source has `batch(step, rows)` and `steps_per_epoch`; the manifest is what checkpoints
  record about the data.
  """
  d = config.data
  if d.format not in DATA_FORMATS:
    raise InputError(f"config.data.format must be one of {DATA_FORMATS}, got {d.format!r}.")
  if d.format != "fragments" and d.dataset != "3dmatch":
    raise InputError(f"config.data.format={d.format!r} is a 3DMatch training set; it needs "
                     f"config.data.dataset='3dmatch', not {d.dataset!r}.")
  if d.format == "spinnet_patches":
    from spinnet_jax.training import patch_files  # pylint: disable=g-import-not-at-top
    if not d.root:
      raise InputError("Set --config.data.root to the folder holding the released patch "
                       "folders train/ and val/ (SpinNet's data/3DMatch/patches).")
    make = lambda split, seed, shuffle: patch_files.PatchFileBatches(
        patch_files.ReleasedPatchFiles(d.root, split), batch_size=config.batch_size,
        points_per_patch=preset.points_per_patch, shuffle=shuffle, seed=seed)
    train = make("train", config.seed, True)
    val = make("val", config.seed + config.eval.seed_offset, False)
    return train, val, {"train": train.files.describe(), "val": val.files.describe()}
  train_set, val_set = build_datasets(config)
  if d.batch_mode not in ("pool", "pairs"):
    raise InputError(f"config.data.batch_mode must be 'pool' or 'pairs', got {d.batch_mode!r}.")
  make = lambda dataset, seed, shuffle: data_lib.PatchBatches(
      dataset, preset, batch_size=config.batch_size, pairs_per_batch=d.pairs_per_batch,
      seed=seed, rotation=d.rotation, positive_radius=d.positive_radius,
      anchors_per_pair=d.anchors_per_pair if d.batch_mode == "pool" else 0,
      pool_pairs=d.pool_pairs, shuffle=shuffle)
  # The published trainer does not shuffle its validation patches.
  return (make(train_set, config.seed, True),
          make(val_set, config.seed + config.eval.seed_offset, False),
          {"train": data_lib.pairs_manifest(train_set), "val": data_lib.pairs_manifest(val_set)})
