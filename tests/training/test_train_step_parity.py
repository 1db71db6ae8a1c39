"""The training step held to the official trainer's: benchmarks/training/train_step_parity.py on
the golden.

The golden (../shared/golden/spinnet_train_step_golden.npz) is three steps of the published
`ThreeDMatch/Train/trainer.py` in float64 from the released weights; the script runs the
trainer `train.py` builds on the same inputs and compares loss, step-0 gradients, the parameters
after the steps and the BatchNorm running statistics with issue 26's bounds.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from helpers import REPO_ROOT, load_file

_SCRIPT = REPO_ROOT / "benchmarks" / "training" / "train_step_parity.py"


def _module():
  return load_file(_SCRIPT)


@pytest.fixture(scope="module")
def measured(shared_dir, weights_home):
  del weights_home  # the official weights in the session's SPINNET_JAX_HOME ("3dmatch")
  parity = _module()
  golden = parity.load_golden(shared_dir / "golden" / "spinnet_train_step_golden.npz")
  return parity, golden, parity.measure(golden, "3dmatch")


@pytest.mark.slow
def test_the_step_is_within_every_bound_of_the_official_one(measured):
  parity, golden, ours = measured
  rows = parity.compare(golden, ours)
  bad = [r for r in rows if not r["ok"]]
  assert not bad, bad
  kinds = {r["kind"] for r in rows}
  assert kinds == {"loss", "gradient", "update", "statistics"}
  # Every parameter tensor is checked: the golden's 26 gradients (bn_mapping has none), and
  # the biases before training-mode BatchNorms are the zero-gradient ones.
  gradients = [r for r in rows if r["kind"] == "gradient"]
  assert len(gradients) == sum(k.startswith("grad0/") for k in golden)
  zero = {r["name"] for r in gradients if r["zero_gradient"]}
  assert zero == {"point_bias", *(f"conv3d/{i}/bias" for i in range(4)),
                  *(f"conv2d/{i}/bias" for i in range(6))}
  assert len([r for r in rows if r["kind"] == "statistics"]) == 2 * 11
  np.testing.assert_allclose(ours["losses"], golden["loss"], rtol=1e-3)


def test_a_wrong_step_fails_the_comparison(measured):
  parity, golden, ours = measured
  # A gradient 1 % too large, and statistics from one forward call per step instead of two,
  # must both be caught.
  worse = dict(ours, gradients={k: v * 1.01 for k, v in ours["gradients"].items()})
  failed = {r["kind"] for r in parity.compare(golden, worse) if not r["ok"]}
  assert failed == {"gradient"}
  initial, final = ours["initial"]["batch_stats"], ours["final"]["batch_stats"]
  # Running averages after 3 steps with two updates each: 0.9**6 of the start remains. Undo one
  # update per step (approximately: the start's weight 0.9**3 instead of 0.9**6).
  drift = {k: initial[k] * (0.9 ** 3 - 0.9 ** 6) + final[k] for k in final}
  worse = dict(ours, final=dict(ours["final"], batch_stats=drift))
  assert "statistics" in {r["kind"] for r in parity.compare(golden, worse) if not r["ok"]}


def test_the_script_refuses_a_file_that_is_not_a_golden(tmp_path):
  bad = tmp_path / "not_golden.npz"
  np.savez(bad, anchors=np.zeros((1, 2, 4, 3)))
  done = subprocess.run([sys.executable, str(_SCRIPT), "--golden", str(bad)],
                        capture_output=True, text=True, timeout=300, check=False)
  assert done.returncode == 2, done.stderr
  assert "not a train-step golden" in done.stderr
