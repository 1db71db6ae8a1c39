"""Damaged checkpoints and workdirs: each fault is caught, named, and recovered without loss.

Faults are injected into copies of a workdir of three saved steps (10, 20, 30; no training) built
once per module. Resuming a real training run past a damaged step is in test_training.py.
"""

from __future__ import annotations

import json
import logging
import pathlib
import shutil

import chex
import jax
import numpy as np
import pytest

import fault_injection as faults
from spinnet_jax.descriptor import checkpoints
from spinnet_jax.descriptor import initialisation
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.training import resume
from test_checkpoints import _perturbed_model
from test_training import tiny_config

STEPS = (10, 20, 30)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  """A workdir with steps 10, 20, 30 of different weights, and those weights."""
  workdir = tmp_path_factory.mktemp("saved")
  base = _perturbed_model(seed=1)
  variables = {step: jax.tree.map(lambda x, s=step: np.asarray(x) + np.float32(s * 1e-3),
                                  _variables(base)) for step in STEPS}
  with checkpoints.TrainCheckpoints(workdir) as manager:
    for step in STEPS:  # step 30 is the best and the latest
      manager.save(step, network_vars=variables[step], train_state={"step": np.int64(step)},
                   preset=base.preset, source="test", data_position={"step": step},
                   config={"seed": 0}, manifest={"pairs": 1},
                   metrics={checkpoints.VALIDATION_METRIC: 1.0 / step})
  return workdir, variables


def _copy(workdir: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
  return pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))


def _targets():
  network_vars = jax.tree.map(np.asarray, checkpoints.network_variables(
      initialisation.random_spinnet(5)))
  return dict(network_vars=network_vars, train_state={"step": np.zeros_like(np.int64(0))})


def _variables(model):
  return checkpoints.network_variables(model.network)


@pytest.mark.parametrize("fault", sorted(faults.step_faults(pathlib.Path("."))))
def test_damaged_latest_step_falls_back_and_is_kept_aside(saved, tmp_path, caplog, fault):
  workdir, models = saved
  run = _copy(workdir, tmp_path)
  damaged = faults.step_faults(run / "checkpoints" / "30")[fault]()
  caplog.set_level(logging.WARNING, logger=checkpoints.__name__)
  with checkpoints.TrainCheckpoints(run) as manager:
    step, restored = manager.restore_latest(**_targets())
    assert step == 20 and manager.all_steps() == [10, 20]
  chex.assert_trees_all_equal(restored["network_vars"], models[20])
  message = caplog.text
  assert "step 30" in message and "resuming from step 20" in message
  assert str(damaged.relative_to(run / "checkpoints" / "30")) in message
  # Nothing deleted: the damaged step sits in checkpoints_damaged/, the others load intact.
  aside = run / checkpoints.DAMAGED_SUBDIR / "30"
  assert aside.is_dir() and (aside / checkpoints.CHECKSUMS_FILE).is_file()
  for intact in (10, 20):
    chex.assert_trees_all_equal(
        _variables(model_lib.restore_model(run / "checkpoints" / str(intact))),
        models[intact])


@pytest.mark.parametrize("flipped", [1, 16])
def test_flipped_bytes_in_weights_are_an_error_naming_step_file_and_fix(saved, tmp_path, flipped):
  run = _copy(saved[0], tmp_path)
  damaged = faults.flip_bytes(faults.array_files(run / "checkpoints" / "30" / "model")[0],
                              flipped)
  for path in (run, run / "checkpoints" / "30"):  # the workdir's best step, and the step itself
    with pytest.raises(checkpoints.CheckpointIntegrityError) as info:
      model_lib.load_pretrained(path)
    message = str(info.value)
    assert "step 30" in message and str(damaged) in message and "SHA-256" in message
    assert "To fix: load another step" in message and "[10, 20]" in message
  assert damaged.exists()  # loading never moves or deletes anything


def test_saved_model_directory_is_verified(tmp_path):
  model = _perturbed_model(seed=4)
  path = checkpoints.save_model(model, tmp_path / "model")
  assert (path / checkpoints.CHECKSUMS_FILE).is_file()
  damaged = faults.flip_bytes(faults.array_files(path / "model")[0])
  with pytest.raises(checkpoints.CheckpointIntegrityError,
                     match=rf"model directory {path} is damaged: {damaged}.*save_model"):
    model_lib.restore_model(path)


def test_checkpoint_without_checksums_loads_with_a_warning(saved, tmp_path, caplog):
  run = _copy(saved[0], tmp_path)
  (run / "checkpoints" / "20" / checkpoints.CHECKSUMS_FILE).unlink()
  caplog.set_level(logging.WARNING, logger=checkpoints.__name__)
  restored = model_lib.restore_model(run / "checkpoints" / "20")
  chex.assert_trees_all_equal(_variables(restored), saved[1][20])
  assert "cannot be verified" in caplog.text


def test_unreadable_step_that_verifies_is_not_moved(saved, tmp_path):
  """A restore failure with intact files (a structure change) must not quarantine good steps."""
  run = _copy(saved[0], tmp_path)
  targets = _targets()
  targets["train_state"] = {"step": np.zeros((), np.int64), "opt_state": np.zeros(3)}
  with checkpoints.TrainCheckpoints(run) as manager:
    with pytest.raises(checkpoints.CheckpointIntegrityError,
                       match=r"(?s)step 30 .*match the checksums.*start a new workdir"):
      manager.restore_latest(**targets)
    assert manager.all_steps() == list(STEPS)
  assert not (run / checkpoints.DAMAGED_SUBDIR).exists()


def test_metrics_with_a_partial_last_line_are_trimmed(tmp_path, caplog):
  path = tmp_path / "metrics.jsonl"
  lines = [json.dumps({"step": s, "loss": 1.0 / s}) for s in (1, 2, 3, 4)]
  path.write_text("\n".join(lines) + '\n{"step": 5, "lo')  # killed mid-write
  caplog.set_level(logging.WARNING)
  resume.trim_metrics(path, last_step=3)
  assert path.read_text().splitlines() == lines[:3]
  assert "dropped 1 unreadable line" in caplog.text


def _as_json(config) -> dict:
  return json.loads(config.to_json_best_effort())


def test_config_change_that_shapes_the_run_is_an_error(tmp_path, caplog):
  config = tiny_config(tmp_path, tmp_path / "cache")
  stored = _as_json(config)
  for field, value in (("batch_size", 8), ("preset.points_per_patch", 128),
                       ("loss.negative_margin", 1.0), ("data.pairs_per_batch", 4)):
    changed = tiny_config(tmp_path, tmp_path / "cache", **{field: value})
    with pytest.raises(checkpoints.ConfigMismatchError) as info:
      resume.check_resumed_config(stored, _as_json(changed), tmp_path / "run", 2)
    message = str(info.value)
    assert field in message and "new workdir" in message and "step 2" in message
    assert f"--config.{field}=" in message
  caplog.set_level(logging.INFO)
  harmless = tiny_config(tmp_path, tmp_path / "cache", num_train_steps=40, log_every_steps=7,
                         **{"data.prefetch": 0})
  resume.check_resumed_config(stored, _as_json(harmless), tmp_path / "run", 2)
  assert "num_train_steps changed from 4 to 40" in caplog.text
  assert "log_every_steps changed from 1 to 7" in caplog.text
