"""Loading models: official names and files, checkpoint directories, presets, errors."""

from __future__ import annotations

import numpy as np
import pytest

import spinnet_jax
from spinnet_jax import checkpoints, weights


def test_load_by_name_uses_the_cache_and_the_preset(weights_home):
  model = spinnet_jax.load_pretrained("kitti")
  assert model.preset.name == "kitti" and "KITTI_best.pkl" in model.source
  assert spinnet_jax.load_pretrained("kitti") is model, "loaded once per process"
  eth = spinnet_jax.load_pretrained("eth")
  assert eth.preset.support_radius == 0.8 and "3DMatch_best.pkl" in eth.source


def test_load_official_file_infers_its_preset(shared_dir):
  model = spinnet_jax.load_pretrained(shared_dir / "weights" / "3DMatch_best.pkl")
  assert model.preset.name == "3dmatch"
  other = spinnet_jax.load_pretrained(shared_dir / "weights" / "KITTI_best.pkl",
                                      preset="kitti_to_3dmatch")
  assert other.preset.name == "kitti_to_3dmatch"


def test_bad_names_and_files(tmp_path):
  with pytest.raises(FileNotFoundError, match="preset name"):
    spinnet_jax.load_pretrained("3dmatchh")
  text = tmp_path / "notes.pkl"
  text.write_text("not a checkpoint")
  with pytest.raises(weights.CheckpointFormatError, match="expected a PyTorch zip checkpoint"):
    spinnet_jax.load_pretrained(text)
  with pytest.raises(ValueError, match="not a SpinNet checkpoint"):
    spinnet_jax.load_pretrained(tmp_path)


def test_orbax_round_trip_keeps_descriptors(weights_home, golden, tmp_path):
  model = spinnet_jax.load_pretrained("3dmatch")
  path = checkpoints.save_model(model, tmp_path / "saved")
  restored = spinnet_jax.load_pretrained(path)
  assert restored.preset == model.preset
  patches = golden("3dmatch")["patches"][:2]
  np.testing.assert_array_equal(
      spinnet_jax.describe_patches(patches, model=restored, normalize=False),
      spinnet_jax.describe_patches(patches, model=model, normalize=False))
