"""How many fragment pairs a training batch spans, published 'pool' batches against 'pairs'.

Prints (1) the spans of every batch of one epoch on the tiny raw-layout fixture of
tests/training/test_training.py (scenes scene_a and scene_b), with configs/3dmatch.py's data
settings and with `--config.data.batch_mode=pairs`; (2) the spans at the published 3DMatch size,
from the schedule alone: 705,940 patches = 35,297 pairs x 20 (the released patch files: 17 of 40,000
patches and one of 25,940, as reported in QingyongHu/SpinNet issues 11 and 30), pools of 2000 pairs,
batch 76, training (shuffled) and validation (not shuffled).

Run:  python benchmarks/training/batch_composition.py
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _load(path: pathlib.Path, name: str):
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def main() -> None:
  sys.path.insert(0, str(ROOT))
  sys.path.insert(0, str(ROOT / "tests"))
  from spinnet_jax.training import data as data_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax.training import fragments as fragments_lib
  from spinnet_jax.training import pool  # pylint: disable=g-import-not-at-top
  fixture = _load(ROOT / "tests" / "training" / "test_training.py", "fixture")
  config = _load(ROOT / "configs" / "3dmatch.py", "config_3dmatch").get_config()
  d = config.data
  with tempfile.TemporaryDirectory() as tmp:
    root = pathlib.Path(tmp) / "fragments"
    centres = [(0.9, 0.9), (1.3, 0.9), (1.3, 1.3), (0.9, 1.4)]
    fixture.write_scene(root, "scene_a", 1, centres)
    fixture.write_scene(root, "scene_b", 2, centres)
    dataset = fragments_lib.ThreeDMatchFragments(root, ["scene_a", "scene_b"],
                                            cache_dir=pathlib.Path(tmp) / "cache")
    for mode in ("pool", "pairs"):
      batches = data_lib.PatchBatches(
          dataset, fixture.TINY_PRESET, batch_size=config.batch_size,
          pairs_per_batch=d.pairs_per_batch, seed=config.seed,
          anchors_per_pair=d.anchors_per_pair if mode == "pool" else 0, pool_pairs=d.pool_pairs)
      spans = [len(batches.pairs_of_step(s)) for s in range(batches.steps_per_epoch)]
      print(f"tiny fixture, {len(dataset.pairs)} pairs, batch {config.batch_size}, mode {mode}: "
            f"{batches.steps_per_epoch} batches per epoch spanning {spans} pairs")
  for shuffle in (True, False):
    schedule = pool.PoolSchedule(35_297, anchors_per_pair=20, pool_pairs=2000, batch_size=76,
                                 shuffle=shuffle, seed=0)
    spans = np.array([len(schedule.pairs_of_step(s)) for s in range(2000)])
    print(f"published size, {'training' if shuffle else 'validation'} (shuffle={shuffle}): "
          f"{schedule.steps_per_epoch} batches per epoch; the first 2000 span {spans.mean():.1f} "
          f"pairs on average (min {spans.min()}, max {spans.max()})")


if __name__ == "__main__":
  main()
