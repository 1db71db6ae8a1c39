"""Loading models: official names and files, checkpoint directories, presets, errors."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

import spinnet_jax
from spinnet_jax.descriptor import checkpoints
from spinnet_jax.weights import torch_checkpoint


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
  with pytest.raises(torch_checkpoint.CheckpointFormatError,
                     match="expected a PyTorch zip checkpoint"):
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


def _batch_statistics(network, volumes) -> tuple[dict, dict]:
  """(running averages, batch statistics) of every BatchNorm after one training-mode forward."""
  from flax import nnx  # pylint: disable=g-import-not-at-top
  running = nnx.to_pure_dict(nnx.state(network, nnx.BatchStat))
  graphdef, state = nnx.split(network)

  def forward(state, volumes):
    trained = nnx.merge(graphdef, state)
    trained.train()
    trained(volumes)
    return nnx.to_pure_dict(nnx.state(trained, nnx.BatchStat))

  updated = jax.jit(forward)(state, volumes)
  # Running averages move as new = 0.9 old + 0.1 batch (momentum 0.9): recover the batch values.
  batch = jax.tree.map(lambda new, old: (np.asarray(new) - 0.9 * np.asarray(old)) / 0.1,
                       updated, running)
  return running, batch


def _norm_layers(tree, path=""):
  if "mean" in tree:
    yield path, tree
    return
  for key, value in tree.items():
    yield from _norm_layers(value, f"{path}/{key}")


def test_training_mode_batch_statistics_match_the_released_running_averages(weights_home, golden):
  # The released running averages were accumulated by the published trainer on 3DMatch; the
  # golden 3DMatch patches in training mode must give batch statistics close to them in every
  # layer. This checks the weight mapping in training mode (the batch-statistics path), which
  # inference parity does not reach. Flax's default one-pass variance failed it (a variance of 0
  # for three point-layer channels, 100x too much for others).
  model = spinnet_jax.load_pretrained("3dmatch")
  patches = golden("3dmatch")["patches"][:16]
  volumes = spinnet_jax.cylindrical_volume(patches, model.preset)
  running, batch = _batch_statistics(model.network, volumes)
  layers = dict(_norm_layers(running))
  assert len(layers) == 1 + 4 + 6
  for path, stats in _norm_layers(batch):
    std = np.sqrt(layers[path]["var"] + 1e-5)
    mean_shift = np.abs(stats["mean"] - layers[path]["mean"]) / std
    var_ratio = stats["var"] / layers[path]["var"]
    assert np.median(mean_shift) < 0.1 and mean_shift.max() < 1.0, (path, mean_shift)
    assert 0.8 < np.median(var_ratio) < 1.25, (path, var_ratio)
    assert 0.3 < var_ratio.min() and var_ratio.max() < 3.0, (path, var_ratio)


def test_random_spinnet_is_the_eagerly_built_network_to_the_bit():
  from flax import nnx  # pylint: disable=g-import-not-at-top
  # pylint: disable-next=g-import-not-at-top
  from spinnet_jax.descriptor import initialisation, network as network_lib
  for seed in (0, 7):
    fast, eager = initialisation.random_spinnet(seed), network_lib.SpinNet(rngs=nnx.Rngs(seed))
    assert nnx.graphdef(fast) == nnx.graphdef(eager)
    chex.assert_trees_all_equal(nnx.to_pure_dict(nnx.state(fast)),
                                nnx.to_pure_dict(nnx.state(eager)))
    chex.assert_trees_all_equal_dtypes(nnx.to_pure_dict(nnx.state(fast)),
                                       nnx.to_pure_dict(nnx.state(eager)))


def test_batch_norm_variance_is_stable_for_channels_with_a_large_mean():
  from spinnet_jax.descriptor import initialisation  # pylint: disable=g-import-not-at-top
  network = initialisation.random_spinnet(0)
  network.train()
  x = 1000.0 + 0.01 * jax.random.normal(jax.random.key(0), (4096, 16))
  y = np.asarray(network.point_norm(x))
  # A one-pass float32 variance would be pure rounding noise here (E[x^2] ~ 1e6, var ~ 1e-4).
  np.testing.assert_allclose(y.std(axis=0), 0.01 / np.sqrt(1e-4 + 1e-5), rtol=0.05)


def test_models_are_immutable_and_cached_ones_are_not_shared_state(weights_home):
  model = spinnet_jax.load_pretrained("3dmatch")
  with pytest.raises(AttributeError, match="immutable"):
    model.preset = spinnet_jax.get_preset("kitti")
  before = jax.tree.map(lambda x: np.array(x, copy=True), model.params)
  network = model.network
  network.train()
  network.point_norm.var[...] = network.point_norm.var[...] * 0.0
  again = spinnet_jax.load_pretrained("3dmatch")
  assert again is model, "still loaded once per process"
  jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, again.params), before)
  assert again.network.point_norm.use_running_average, "still in inference mode"


def test_the_issue_snippet_cannot_corrupt_the_cached_model(weights_home):
  from flax import nnx  # pylint: disable=g-import-not-at-top
  model = spinnet_jax.load_pretrained("3dmatch")
  before = np.array(model.params["point_kernel"], copy=True)
  assert all(isinstance(leaf, jax.Array) for leaf in jax.tree.leaves(model.params))
  assert not any(isinstance(leaf, nnx.Variable) for leaf in jax.tree.leaves(
      model.params, is_leaf=lambda x: isinstance(x, nnx.Variable)))
  with pytest.raises(TypeError):
    model.params["point_kernel"][...] = 0  # the issue's snippet: jax arrays are immutable
  copy = model.params
  copy["point_kernel"] = np.zeros_like(before)  # replaces an entry of this container only
  fn = spinnet_jax.make_describe_fn(model)
  fn_params = fn.params
  fn_params["point_kernel"] = np.zeros_like(before)
  merged = nnx.merge(model.graphdef, model.params)
  merged.point_kernel[...] = 0  # the merged module has its own variables
  np.testing.assert_array_equal(spinnet_jax.load_pretrained("3dmatch").params["point_kernel"],
                                before)
  np.testing.assert_array_equal(fn.params["point_kernel"], before)
