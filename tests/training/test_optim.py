"""The optax chain equals torch's Adam with weight_decay, and the schedules match
docs/model.md section 4."""

from __future__ import annotations

import ml_collections
import numpy as np
import optax
import pytest

from spinnet_jax.training import optim
from helpers import REPO_ROOT


def _optim_config(**overrides) -> ml_collections.ConfigDict:
  config = ml_collections.ConfigDict(dict(
      learning_rate=1e-3, b1=0.9, b2=0.999, eps=1e-8, weight_decay=1e-6,
      schedule="reference", decay_factor=0.5, decay_every_epochs=5))
  config.update(overrides)
  return config


def _torch_adam_reference(params, grads_fn, steps, lr, b1, b2, eps, weight_decay):
  """torch.optim.Adam's documented update, written out in float64 (no torch needed)."""
  p = np.array(params, np.float64)
  m = np.zeros_like(p)
  v = np.zeros_like(p)
  for t in range(1, steps + 1):
    g = grads_fn(p) + weight_decay * p      # L2 decay added to the gradient first
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    m_hat = m / (1 - b1 ** t)
    v_hat = v / (1 - b2 ** t)
    p = p - lr * m_hat / (np.sqrt(v_hat) + eps)
  return p


def test_chain_equals_l2_decay_then_adam_on_a_toy_problem():
  # A large decay makes the difference from AdamW (decay applied after Adam) visible.
  config = _optim_config(weight_decay=0.3, schedule="constant")
  target = np.array([1.0, -2.0, 0.5, 3.0])
  grads_fn = lambda p: 2.0 * (p - target)
  params = np.array([0.2, 0.1, -0.4, 1.0], np.float32)
  optimizer = optim.make_optimizer(config, steps_per_epoch=10)
  state = optimizer.init(params)
  p = params
  for _ in range(25):
    updates, state = optimizer.update(grads_fn(p).astype(np.float32), state, p)
    p = optax.apply_updates(p, updates)
  expected = _torch_adam_reference(params, grads_fn, 25, 1e-3, 0.9, 0.999, 1e-8, 0.3)
  np.testing.assert_allclose(p, expected, rtol=0, atol=1e-6)
  adamw = optax.adamw(1e-3, weight_decay=0.3)
  s, q = adamw.init(params), params
  for _ in range(25):
    u, s = adamw.update(grads_fn(q).astype(np.float32), s, q)
    q = optax.apply_updates(q, u)
  assert np.max(np.abs(np.asarray(q) - expected)) > 1e-5  # the test can tell AdamW apart


def test_reference_schedule_matches_the_published_trainer():
  schedule = optim.learning_rate_schedule(_optim_config(), steps_per_epoch=3)
  lr_per_epoch = [float(schedule(3 * epoch + 2)) for epoch in range(20)]
  expected = [1e-3] + [5e-4] * 5 + [2.5e-4] * 5 + [1.25e-4] * 5 + [6.25e-5] * 4
  np.testing.assert_allclose(lr_per_epoch, expected, rtol=1e-6)
  assert float(schedule(0)) == pytest.approx(1e-3) and float(schedule(3)) == pytest.approx(5e-4)


def test_kitti_interval_and_staircase():
  kitti = optim.learning_rate_schedule(_optim_config(decay_every_epochs=7), steps_per_epoch=1)
  np.testing.assert_allclose([float(kitti(e)) for e in (0, 1, 7, 8, 14, 15, 19)],
                             [1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4, 1.25e-4, 1.25e-4], rtol=1e-6)
  stair = optim.learning_rate_schedule(_optim_config(schedule="staircase"), steps_per_epoch=1)
  np.testing.assert_allclose([float(stair(e)) for e in (0, 4, 5, 9, 10, 15)],
                             [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 1.25e-4], rtol=1e-6)


def test_describe_schedule_prints_the_spec_epochs():
  text = optim.describe_schedule(_optim_config(), num_epochs=20)
  assert text == ("reference schedule over 20 epochs: epoch 0: 1.000e-03; epochs 1-5: 5.000e-04; "
                  "epochs 6-10: 2.500e-04; epochs 11-15: 1.250e-04; epochs 16-19: 6.250e-05")


def test_unknown_schedule_is_refused():
  with pytest.raises(ValueError, match="choose one of"):
    optim.learning_rate_schedule(_optim_config(schedule="cosine"), steps_per_epoch=1)


def _config_file(name: str):
  from helpers import load_file  # pylint: disable=g-import-not-at-top
  return load_file(REPO_ROOT / "configs" / f"{name}.py", f"config_{name}").get_config()


def test_published_configs_print_the_spec_schedule():
  config = _config_file("3dmatch")
  assert (config.batch_size, config.num_epochs, config.optim.weight_decay) == (76, 20, 1e-6)
  assert (config.loss.positive_margin, config.loss.negative_margin) == (0.1, 1.4)
  assert optim.describe_schedule(config.optim, config.num_epochs) == (
      "reference schedule over 20 epochs: epoch 0: 1.000e-03; epochs 1-5: 5.000e-04; "
      "epochs 6-10: 2.500e-04; epochs 11-15: 1.250e-04; epochs 16-19: 6.250e-05")
  config = _config_file("kitti")
  assert config.batch_size == 60
  assert optim.describe_schedule(config.optim, config.num_epochs) == (
      "reference schedule over 20 epochs: epoch 0: 1.000e-03; epochs 1-7: 5.000e-04; "
      "epochs 8-14: 2.500e-04; epochs 15-19: 1.250e-04")


def test_train_py_rejects_a_misspelt_override():
  import subprocess, sys  # pylint: disable=g-import-not-at-top,multiple-imports
  repo = REPO_ROOT
  result = subprocess.run([sys.executable, "train.py", "--config", "configs/smoke.py",
                           "--config.batch_szie=3"], cwd=repo, capture_output=True, text=True,
                          timeout=120, check=False)
  assert result.returncode != 0
  assert "batch_szie" in result.stderr
