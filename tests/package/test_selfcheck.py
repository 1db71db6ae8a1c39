"""`python -m spinnet_jax.selfcheck` against the golden shipped inside the package.

These tests need only the package and the released weights (../shared/weights in the development
checkout, else the user's SPINNET_JAX_HOME): they run outside the checkout too.
"""

from __future__ import annotations

import importlib.resources
import subprocess
import sys

import jax
import numpy as np
import pytest

from spinnet_jax import selfcheck


def test_the_shipped_golden_is_small_and_says_where_it_came_from():
  folder = importlib.resources.files("spinnet_jax") / "selfcheck_data"
  npz = folder / "selfcheck_golden.npz"
  assert npz.is_file() and len(npz.read_bytes()) <= 1_000_000
  assert "QingyongHu/SpinNet" in (folder / "README.md").read_text()
  g = selfcheck.golden()
  for name in selfcheck.MODELS:
    assert g[f"{name}_patches"].shape[1:] == (2048, 3)
    assert g[f"{name}_descriptor"].shape == (len(g[f"{name}_patches"]), 32)
    assert "QingyongHu/SpinNet@" in str(g[f"{name}_source"])
  assert g["3dmatch_num_neighbors"].min() < 2048  # the repeat-padding branch is covered


@pytest.mark.slow
def test_selfcheck_command_passes(tmp_path, released_weights):
  del released_weights  # the session's SPINNET_JAX_HOME, inherited by the child
  result = subprocess.run([sys.executable, "-m", "spinnet_jax.selfcheck"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)
  assert result.returncode == 0, result.stdout + result.stderr[-3000:]
  lines = result.stdout.splitlines()
  assert [line.split(":")[:2] for line in lines[:2]] == [["3dmatch", " pass"], ["kitti", " pass"]]
  assert "min cosine" in lines[0] and "max |difference|" in lines[0]
  assert "self-check passed" in result.stdout


def _with_one_weight_changed(model, delta):
  """The model with one scalar of its largest kernel moved by `delta`."""
  from flax import nnx  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  leaves, treedef = jax.tree.flatten(model.params)
  biggest = int(np.argmax([leaf.size for leaf in leaves]))
  changed = np.array(leaves[biggest])
  changed.reshape(-1)[0] += delta
  leaves[biggest] = jax.numpy.asarray(changed)
  network = nnx.merge(model.graphdef, jax.tree.unflatten(treedef, leaves))
  return spinnet_jax.SpinNetModel(network, model.preset, model.source + " (one weight changed)")


@pytest.mark.slow
def test_selfcheck_fails_when_one_weight_is_altered(released_weights):
  del released_weights
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  released = spinnet_jax.load_pretrained("3dmatch")
  good = selfcheck.check("3dmatch", model=released)
  assert good.passed, good.line()
  for delta in (0.05, 0.01):
    bad = selfcheck.check("3dmatch", model=_with_one_weight_changed(released, delta))
    assert not bad.passed and "FAIL" in bad.line(), bad.line()
    assert bad.max_abs_difference > selfcheck.MAX_ABS_DIFFERENCE


def test_one_patch_may_differ_by_rounding_but_not_two():
  one = selfcheck.CheckResult("3dmatch", "x", 4, 0.9999999, 1.0e-3, 3e-6)
  two = selfcheck.CheckResult("3dmatch", "x", 4, 0.9999999, 1.0e-3, 2e-4)
  huge = selfcheck.CheckResult("3dmatch", "x", 4, 0.99995, 2e-2, 3e-6)
  assert one.passed and not two.passed and not huge.passed


def test_nan_descriptors_fail(monkeypatch):
  """check() itself, on a network whose descriptors come out NaN, reports a failure."""
  from spinnet_jax import api  # pylint: disable=g-import-not-at-top

  class Broken:
    source = "a model whose descriptors are NaN"

  monkeypatch.setattr(api, "describe_patches",
                      lambda patches, **k: np.full((len(patches), 32), np.nan, np.float32))
  bad = selfcheck.check("3dmatch", model=Broken())
  assert not bad.passed and "FAIL" in bad.line(), bad.line()
  assert bad.min_cosine == -1.0 and bad.max_abs_difference == float("inf")
  assert not selfcheck.CheckResult("3dmatch", "x", 4, float("nan"), float("nan")).passed
