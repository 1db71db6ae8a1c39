"""Round trips of model checkpoints and training workdirs through
spinnet_jax.descriptor.checkpoints."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from spinnet_jax.descriptor import checkpoints
from spinnet_jax.descriptor import initialisation
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import presets


def _perturbed_model(seed: int) -> model_lib.SpinNetModel:
  """A model whose params and running statistics differ from a fresh SpinNet(rngs=Rngs(0))."""
  network = initialisation.random_spinnet(seed)
  variables = checkpoints.network_variables(network)
  rng = np.random.default_rng(seed)
  variables["batch_stats"] = jax.tree.map(
      lambda x: np.asarray(x) + rng.uniform(0.1, 1.0, np.shape(x)).astype(np.float32),
      variables["batch_stats"])
  checkpoints.load_network_variables(network, variables)
  network.eval()
  preset = presets.get_preset("kitti").replace(name="custom", support_radius=1.5)
  return model_lib.SpinNetModel(network=network, preset=preset, source="test")


def test_save_restore_model_round_trip(tmp_path):
  model = _perturbed_model(seed=3)
  written = checkpoints.save_model(model, tmp_path / "model")
  restored = model_lib.restore_model(written)
  assert restored.preset == model.preset
  chex.assert_trees_all_equal(checkpoints.network_variables(restored.network),
                              checkpoints.network_variables(model.network))
  fresh = checkpoints.network_variables(initialisation.random_spinnet(0))
  # The round trip must carry real values, not a freshly initialised network.
  assert not np.allclose(jax.tree.leaves(fresh["batch_stats"])[0],
                         jax.tree.leaves(checkpoints.network_variables(
                             restored.network)["batch_stats"])[0])
  volume = np.random.default_rng(0).normal(
      size=(2, 9, 4, 8, 5, 3)).astype(np.float32) * 0.05
  np.testing.assert_array_equal(np.asarray(restored.network(volume)),
                                np.asarray(model.network(volume)))


def test_save_model_refuses_to_overwrite(tmp_path):
  model = _perturbed_model(seed=1)
  checkpoints.save_model(model, tmp_path / "m")
  with pytest.raises(FileExistsError, match="overwrite=True"):
    checkpoints.save_model(model, tmp_path / "m")
  checkpoints.save_model(model, tmp_path / "m", overwrite=True)


def _save_step(manager, step, model, val_loss):
  manager.save(step, network_vars=checkpoints.network_variables(model.network),
               train_state={"step": np.int64(step)}, preset=model.preset, source="test",
               data_position={"step": step}, config={"seed": 0}, manifest={"pairs": 1},
               metrics=None if val_loss is None else {checkpoints.VALIDATION_METRIC: val_loss})


def test_workdir_restores_best_by_validation_loss(tmp_path):
  models = {step: _perturbed_model(seed=step) for step in (10, 20, 30, 40, 50)}
  losses = {10: 0.9, 20: 0.4, 30: 0.7, 40: 0.8, 50: 0.6}
  with checkpoints.TrainCheckpoints(tmp_path, keep_last=2) as manager:
    for step, model in models.items():
      _save_step(manager, step, model, losses[step])
    # The last two and the best are kept.
    assert manager.all_steps() == [20, 40, 50]
    assert manager.best_step() == 20
  assert checkpoints.best_step(tmp_path) == 20
  for path in (tmp_path, tmp_path / "checkpoints"):
    restored = model_lib.restore_model(path)
    chex.assert_trees_all_equal(checkpoints.network_variables(restored.network),
                                checkpoints.network_variables(models[20].network))


def test_snapshots_without_a_loss_warn_nothing_and_never_rank_best(tmp_path, caplog):
  """Half-epoch snapshots carry no validation loss: no Orbax warning per save, the best step
  is still the lowest loss, and the latest snapshots are kept."""
  models = {step: _perturbed_model(seed=step) for step in (10, 20, 30, 40)}
  losses = {10: 0.9, 20: None, 30: 0.5, 40: None}
  with caplog.at_level("WARNING"):
    with checkpoints.TrainCheckpoints(tmp_path, keep_last=2) as manager:
      for step, model in models.items():
        _save_step(manager, step, model, losses[step])
      assert manager.all_steps() == [30, 40]
      assert manager.best_step() == 30
  assert "metrics" not in caplog.text, caplog.text
  assert checkpoints.best_step(tmp_path) == 30
  first = tmp_path / "first"
  with checkpoints.TrainCheckpoints(first) as manager:  # snapshots only: the latest is used
    for step in (10, 20):
      _save_step(manager, step, models[step], None)
  assert checkpoints.best_step(first) == 20


def test_training_state_round_trip_and_missing_step(tmp_path):
  model = _perturbed_model(seed=2)
  train_state = {"step": np.int64(7), "rng": np.arange(2, dtype=np.uint32),
                 "opt_state": {"mu": np.ones(3, np.float32)}}
  with checkpoints.TrainCheckpoints(tmp_path) as manager:
    manager.save(7, network_vars=checkpoints.network_variables(model.network),
                 train_state=train_state, preset=model.preset, source="test",
                 data_position={"epoch": 1, "batch": 4}, config={"lr": 1e-3},
                 manifest={"scenes": ["a"]})
    target_vars = checkpoints.network_variables(initialisation.random_spinnet(5))
    target_state = jax.tree.map(np.zeros_like, train_state)
    restored = manager.restore(7, network_vars=target_vars, train_state=target_state)
    chex.assert_trees_all_equal(restored["train_state"], train_state)
    assert restored["data_position"] == {"epoch": 1, "batch": 4}
    assert restored["config"] == {"lr": 1e-3}
    with pytest.raises(FileNotFoundError, match=r"steps that exist: \[7\]"):
      manager.restore(8, network_vars=target_vars, train_state=target_state)


def test_restore_model_errors_say_what_was_expected(tmp_path):
  with pytest.raises(FileNotFoundError, match="does not exist"):
    model_lib.restore_model(tmp_path / "nowhere")
  (tmp_path / "junk").mkdir()
  (tmp_path / "junk" / "weights.bin").write_bytes(b"x")
  with pytest.raises(ValueError, match=r"model/ and metadata/.*weights\.bin"):
    model_lib.restore_model(tmp_path / "junk")
  (tmp_path / "run" / "checkpoints").mkdir(parents=True)
  with pytest.raises(FileNotFoundError, match="No checkpoint steps"):
    model_lib.restore_model(tmp_path / "run")
