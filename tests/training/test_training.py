"""The training pipeline end to end on a tiny raw-layout data set written by the test.

The data set is a bumpy floor with boxes, cut into overlapping fragments seen from cameras 1.5 m
above it; each fragment is stored in its camera frame as `cloud_bin_<i>.npz` with its pose in
`cloud_bin_<i>.info.txt`, the 3DMatch layout. The grid is tiny so every run compiles and trains in
seconds on a CPU.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
import shutil
import subprocess
import sys
import textwrap

import chex
import jax
import ml_collections
import numpy as np
import pytest

import fault_injection as faults
from spinnet_jax.descriptor import checkpoints
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import patches as patches_lib
from spinnet_jax.descriptor import presets
from spinnet_jax.datasets.base import DatasetLayoutError
from spinnet_jax.errors import InputError
from spinnet_jax.training import defaults as base
from spinnet_jax.training import data as data_lib
from spinnet_jax.training import fragments as fragments_lib
from spinnet_jax.training import loop
from spinnet_jax.training import inputs
from helpers import REPO_ROOT as REPO

# Elevation > 8 rings: the last (dilation 16) convolution must see more than zero padding.
TINY_PRESET = presets.get_preset("3dmatch").replace(
    name="tiny", elevation_rings=10, azimuth_sectors=8, points_per_voxel=4, points_per_patch=64,
    voxel_radius=0.08)


def _surface(rng: np.random.Generator, size: float = 3.0, spacing: float = 0.03) -> np.ndarray:
  """A bumpy floor with a few boxes on it, in scene coordinates (z up)."""
  xy = np.stack(np.meshgrid(np.arange(0, size, spacing), np.arange(0, size, spacing)), -1)
  xy = xy.reshape(-1, 2) + rng.uniform(-0.004, 0.004, (xy.size // 2, 2))
  z = 0.08 * np.sin(3.1 * xy[:, 0]) * np.cos(2.3 * xy[:, 1]) + 0.04 * np.sin(7 * xy[:, 1])
  points = [np.column_stack([xy, z])]
  for _ in range(6):
    centre = rng.uniform(0.3, size - 0.3, 2)
    w, h = rng.uniform(0.15, 0.35, 2)
    top = np.stack(np.meshgrid(np.arange(-w, w, spacing), np.arange(-w, w, spacing)), -1)
    top = top.reshape(-1, 2)
    points.append(np.column_stack([top + centre, np.full(len(top), h)]))
    side = np.stack(np.meshgrid(np.arange(-w, w, spacing), np.arange(0, h, spacing)), -1)
    side = side.reshape(-1, 2)
    points.append(np.column_stack([centre[0] + side[:, 0], np.full(len(side), centre[1] - w),
                                   side[:, 1]]))
  return np.concatenate(points)


def _camera_pose(rng, centre_xy) -> np.ndarray:
  """Fragment-to-scene pose of a camera 1.5 m above `centre_xy`, looking down (z forward)."""
  yaw = rng.uniform(0, 2 * np.pi)
  c, s = np.cos(yaw), np.sin(yaw)
  down = np.array([[c, -s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]])  # camera z -> scene -z
  pose = np.eye(4)
  pose[:3, :3] = down
  pose[:3, 3] = [centre_xy[0], centre_xy[1], 1.5]
  return pose


def write_scene(root: pathlib.Path, scene: str, seed: int, centres) -> None:
  """Writes fragments of one synthetic scene in the 3DMatch raw layout."""
  rng = np.random.default_rng(seed)
  world = _surface(rng)
  folder = root / scene
  folder.mkdir(parents=True)
  for i, centre in enumerate(centres):
    pose = _camera_pose(rng, centre)
    visible = world[np.max(np.abs(world[:, :2] - centre), axis=1) < 0.7]
    local = (visible - pose[:3, 3]) @ pose[:3, :3]
    np.savez(folder / f"cloud_bin_{i}.npz", points=local.astype(np.float32))
    with open(folder / f"cloud_bin_{i}.info.txt", "w") as f:
      f.write(f"{scene}\tseq-01\t{i}\t{i + 1}\n")
      np.savetxt(f, pose, delimiter="\t")


def write_tiny_dataset(root: pathlib.Path) -> pathlib.Path:
  """Two training scenes of four fragments and a validation scene of three (`tiny_config`'s)."""
  centres = [(0.9, 0.9), (1.3, 0.9), (1.3, 1.3), (0.9, 1.4)]
  write_scene(root, "scene_a", 1, centres)
  write_scene(root, "scene_b", 2, centres)
  write_scene(root, "scene_val", 3, centres[:3])
  return root


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> pathlib.Path:
  return write_tiny_dataset(tmp_path_factory.mktemp("fragments"))


def tiny_config(root: pathlib.Path, cache: pathlib.Path, **overrides) -> ml_collections.ConfigDict:
  config = base.default_config("3dmatch")
  config.name = "tiny"
  config.preset = base.preset_config(TINY_PRESET)
  config.data.root = str(root)
  config.data.train_scenes = ("scene_a", "scene_b")
  config.data.val_scenes = ("scene_val",)
  config.data.cache_dir = str(cache)
  config.data.pairs_per_batch = 2
  config.batch_size = 4
  config.num_train_steps = 4
  config.log_every_steps = 1
  config.checkpoint_every_steps = 2
  config.eval.num_batches = 1
  config.update_from_flattened_dict(overrides)
  return config


def test_pairs_overlap_and_cache(dataset_root, tmp_path):
  dataset = fragments_lib.ThreeDMatchFragments(dataset_root, ["scene_a"], cache_dir=tmp_path)
  assert dataset.pairs and all(p.overlap > 0.3 for p in dataset.pairs)
  assert len(list(tmp_path.glob("scene_a-*.json"))) == 1
  pair = dataset.pairs[0]
  source = dataset.load_points(pair.source_key)
  target = dataset.load_points(pair.target_key)
  moved = source @ pair.transform[:3, :3].T + pair.transform[:3, 3]
  near = np.min(np.linalg.norm(moved[:200, None] - target[None], axis=-1), axis=1)
  assert np.mean(near < 0.03) > 0.3  # the ground truth aligns the fragments
  again = fragments_lib.ThreeDMatchFragments(dataset_root, ["scene_a"], cache_dir=tmp_path)
  assert [p.name for p in again.pairs] == [p.name for p in dataset.pairs]


@pytest.mark.parametrize("num_points", [1000, 1500, 9000])  # padded to 1024, 2048, 16384 rows
def test_training_patches_are_the_patches_describe_cuts(num_points):
  """The padded training cloud gives describe's patches for the same key, row for row."""
  cloud = _surface(np.random.default_rng(0))[:num_points]
  keypoints = cloud[np.random.default_rng(1).choice(num_points, 12, replace=False)]
  got = data_lib.build_patches(cloud, keypoints, TINY_PRESET, seed=7)
  want, _ = patches_lib.extract_patches(cloud.astype(np.float32), keypoints.astype(np.float32),
                                        TINY_PRESET, key=jax.random.key(7))
  np.testing.assert_array_equal(got, np.asarray(want))
  other = data_lib.build_patches(cloud, keypoints, TINY_PRESET, seed=8)
  assert not np.array_equal(other, got)  # the seed draws the patch


def test_batches_are_deterministic_and_positives_correspond(dataset_root, tmp_path):
  dataset = fragments_lib.ThreeDMatchFragments(dataset_root, ["scene_a"], cache_dir=tmp_path)
  batches = data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=4, pairs_per_batch=2, seed=5)
  first, again = batches.batch(3), batches.batch(3)
  chex.assert_trees_all_equal(first, again)
  chex.assert_shape(first["anchor_offsets"], (4, 64, 3))
  chex.assert_shape(first["positive_keypoints"], (4, 3))
  np.testing.assert_array_equal(first["anchor_offsets"][:, -1], 0.0)
  assert not np.array_equal(batches.batch(4)["anchor_keypoints"], first["anchor_keypoints"])
  # Positives are rotated with their fragment, so patch shapes agree only up to a rotation:
  # compare the sorted distances of the patch points to their keypoint.
  for a, p in zip(first["anchor_offsets"], first["positive_offsets"]):
    assert abs(np.median(np.linalg.norm(a, axis=1)) - np.median(np.linalg.norm(p, axis=1))) < 0.05
  local = batches.batch(3, rows=slice(2, 4))
  np.testing.assert_array_equal(local["anchor_keypoints"], first["anchor_keypoints"][2:])


@pytest.fixture(scope="module")
def whole_run(dataset_root, tmp_path_factory):
  """One uninterrupted tiny run (checkpoints at steps 2, 4): (workdir, overlap cache, summary)."""
  cache = tmp_path_factory.mktemp("overlap")
  workdir = tmp_path_factory.mktemp("whole") / "run"
  return workdir, cache, loop.train_and_evaluate(tiny_config(dataset_root, cache), workdir)


def _step_variables(workdir: pathlib.Path, step: int) -> dict:
  return checkpoints.network_variables(
      model_lib.restore_model(workdir / "checkpoints" / str(step)).network)


@pytest.mark.slow
def test_resume_gives_the_parameters_of_an_uninterrupted_run(dataset_root, whole_run, tmp_path):
  workdir, cache, whole = whole_run
  assert whole["steps"] == 4 and whole["start_step"] == 0
  losses = [loss for _, loss in whole["train_losses"]]
  assert all(np.isfinite(losses))
  # Stop after the checkpoint at step 2, then rerun the full command: it resumes from step 2.
  loop.train_and_evaluate(tiny_config(dataset_root, cache, num_train_steps=2), tmp_path / "split")
  resumed = loop.train_and_evaluate(tiny_config(dataset_root, cache), tmp_path / "split")
  assert resumed["start_step"] == 2 and resumed["steps"] == 4
  for run in (workdir, tmp_path / "split"):
    with checkpoints.TrainCheckpoints(run) as manager:
      assert manager.latest_step() == 4
  chex.assert_trees_all_equal(_step_variables(workdir, 4), _step_variables(tmp_path / "split", 4))
  steps = [json.loads(line)["step"] for line in
           (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
  assert steps == sorted(steps) and steps[-1] == 4
  best = model_lib.restore_model(workdir)  # the workdir: the best checkpoint
  assert best.preset == TINY_PRESET


def test_resume_past_a_damaged_step_gives_the_uninterrupted_parameters(dataset_root, whole_run,
                                                                       tmp_path, caplog):
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  faults.flip_bytes(faults.array_files(run / "checkpoints" / "4" / "train_state")[0])
  with open(run / "metrics.jsonl", "a") as f:
    f.write('{"step": 5, "loss": 0.')  # and a run killed while writing its metrics
  caplog.set_level(logging.WARNING)
  summary = loop.train_and_evaluate(tiny_config(dataset_root, cache), run)
  assert summary["start_step"] == 2 and "resuming from step 2 instead" in caplog.text
  assert "step 4 of the training run" in caplog.text and "train_state/" in caplog.text
  assert (run / checkpoints.DAMAGED_SUBDIR / "4" / "train_state").is_dir()  # kept, not deleted
  # Steps 2 -> 4 again from the intact step 2: the same parameters as the undamaged run.
  chex.assert_trees_all_equal(_step_variables(run, 4), _step_variables(workdir, 4))
  steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
  assert steps == sorted(steps) and steps[-1] == 4


def test_resume_with_another_batch_size_is_refused_and_changes_nothing(dataset_root, whole_run,
                                                                       tmp_path):
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  with pytest.raises(checkpoints.ConfigMismatchError,
                     match=r"batch_size: 4 in the checkpoint, 8 now.*new workdir"):
    loop.train_and_evaluate(tiny_config(dataset_root, cache, batch_size=8, num_train_steps=6), run)
  for step in (2, 4):
    assert checkpoints.verify_checksums(run / "checkpoints" / str(step))
  assert not (run / checkpoints.DAMAGED_SUBDIR).exists()


# What resumes on other data on purpose (searched for as a whole: a tmp_path holds its test's name).
FLAG = "--config.resume_on_other_data=True"


@pytest.fixture(scope="module")
def more_pairs_root(tmp_path_factory) -> pathlib.Path:
  """The tiny data set with a fifth fragment in each training scene: 20 training pairs, not 12
  (so another epoch length), and the same validation scene."""
  root = tmp_path_factory.mktemp("more_pairs")
  centres = [(0.9, 0.9), (1.3, 0.9), (1.3, 1.3), (0.9, 1.4), (1.1, 1.15)]
  write_scene(root, "scene_a", 1, centres)
  write_scene(root, "scene_b", 2, centres)
  write_scene(root, "scene_val", 3, centres[:3])
  return root


def _train_manifest(root: pathlib.Path, cache: pathlib.Path) -> dict:
  return data_lib.pairs_manifest(fragments_lib.ThreeDMatchFragments(
      root, ["scene_a", "scene_b"], cache_dir=cache))


def _stored_manifest(workdir: pathlib.Path, step: int) -> dict:
  """The data manifest saved with a checkpoint step (read with Orbax, arrays left alone)."""
  import orbax.checkpoint as ocp  # pylint: disable=g-import-not-at-top
  manager = ocp.CheckpointManager(workdir / checkpoints.CHECKPOINT_SUBDIR,
                                  item_names=(checkpoints.MANIFEST_ITEM,))
  try:
    return manager.restore(step, args=ocp.args.Composite(**{
        checkpoints.MANIFEST_ITEM: ocp.args.JsonRestore()}))[checkpoints.MANIFEST_ITEM]
  finally:
    manager.close()


def test_resume_on_other_data_is_refused_naming_both_data_sets(dataset_root, more_pairs_root,
                                                              whole_run, tmp_path):
  """Issue 34: data.root may change, the pairs may not (their count sets the epoch length, so
  the learning-rate schedule and the batch stream)."""
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  before = (run / "metrics.jsonl").read_text()
  old, new = _train_manifest(dataset_root, cache), _train_manifest(more_pairs_root, cache)
  assert (old["num_pairs"], new["num_pairs"]) == (12, 20)
  with pytest.raises(InputError) as refused:
    loop.train_and_evaluate(tiny_config(more_pairs_root, cache, num_train_steps=6), run)
  message = str(refused.value)
  assert "\n" not in message, message
  for data in (old, new):  # both data sets: root, pair count and short hash
    assert data["root"] in message and f"{data['num_pairs']} pairs" in message, message
    assert data["pairs_sha256"][:8] in message, message
  assert message.index(old["root"]) < message.index(new["root"]), message  # checkpoint's first
  assert f"--workdir {run}-2" in message and FLAG in message
  with checkpoints.TrainCheckpoints(run) as manager:
    assert manager.all_steps() == [2, 4]
  for step in (2, 4):
    assert checkpoints.verify_checksums(run / "checkpoints" / str(step))
  assert (run / "metrics.jsonl").read_text() == before


def test_resume_on_other_data_on_purpose_warns_and_records_the_switch(
    dataset_root, more_pairs_root, whole_run, tmp_path, caplog):
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  old, new = _train_manifest(dataset_root, cache), _train_manifest(more_pairs_root, cache)
  caplog.set_level(logging.WARNING)
  summary = loop.train_and_evaluate(
      tiny_config(more_pairs_root, cache, num_train_steps=6, resume_on_other_data=True), run)
  assert summary["start_step"] == 4 and summary["steps"] == 6
  switched = [r.getMessage() for r in caplog.records
              if r.levelno == logging.WARNING and FLAG in r.getMessage()]
  assert len(switched) == 1, caplog.text
  assert old["root"] in switched[0] and new["root"] in switched[0] and "step 4" in switched[0]
  stored = _stored_manifest(run, 6)
  assert stored["train"]["pairs_sha256"] == new["pairs_sha256"]
  # The checkpoint says the run switched data at step 4, and from what.
  [switch] = stored["data_switches"]
  assert switch["step"] == 4 and switch["changed"] == ["train"]
  assert switch["from"]["train"]["pairs_sha256"] == old["pairs_sha256"]
  assert switch["from"]["train"]["num_pairs"] == 12 and switch["from"]["train"]["root"] == old[
      "root"]
  # Later resumes on the new data need no flag (and keep the record); the old data is now other.
  caplog.clear()
  again = loop.train_and_evaluate(tiny_config(more_pairs_root, cache, num_train_steps=6), run)
  assert again["start_step"] == 6
  assert FLAG not in caplog.text
  with pytest.raises(InputError, match=re.escape(FLAG)):
    loop.train_and_evaluate(tiny_config(dataset_root, cache, num_train_steps=8), run)


def test_resume_on_the_same_data_moved_to_another_folder_is_silent(dataset_root, whole_run,
                                                                  tmp_path, caplog):
  """Same pairs (hash and count) under another root: data.root alone is a harmless change."""
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  moved = pathlib.Path(shutil.copytree(dataset_root, tmp_path / "moved"))
  caplog.set_level(logging.WARNING)
  summary = loop.train_and_evaluate(tiny_config(moved, cache), run)
  assert summary["start_step"] == 4
  warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
  assert all(m.startswith(("Resuming from step 4", "The run in")) for m in warnings), warnings
  assert str(dataset_root) not in caplog.text and str(moved) not in caplog.text


def test_train_py_refuses_other_data_in_one_line(dataset_root, more_pairs_root, whole_run,
                                                 tmp_path):
  workdir, cache, _ = whole_run
  run = pathlib.Path(shutil.copytree(workdir, tmp_path / "run"))
  config_file = tmp_path / "tiny_config.py"
  config_file.write_text(textwrap.dedent(f"""
      import sys
      sys.path[:0] = {[str(REPO / "tests" / "training"), str(REPO / "tests")]!r}
      from test_training import tiny_config

      def get_config():
        return tiny_config({str(dataset_root)!r}, {str(cache)!r}, num_train_steps=6)
      """))
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
  done = subprocess.run(
      [sys.executable, str(REPO / "train.py"), "--config", str(config_file),
       f"--config.data.root={more_pairs_root}", f"--workdir={run}"],
      capture_output=True, text=True, timeout=600, check=False, cwd=tmp_path, env=env)
  assert done.returncode == 2, done.stderr[-3000:]
  errors = [line for line in done.stderr.splitlines() if "error" in line.lower()]
  assert len(errors) == 1, done.stderr[-3000:]
  assert errors[0].startswith("train.py: error: ")
  assert str(dataset_root) in errors[0] and str(more_pairs_root) in errors[0]
  assert FLAG in errors[0]
  with checkpoints.TrainCheckpoints(run) as manager:
    assert manager.all_steps() == [2, 4]

@pytest.mark.slow
def test_non_finite_loss_stops_with_the_step(dataset_root, tmp_path):
  config = tiny_config(dataset_root, tmp_path / "cache", **{"optim.learning_rate": 1e30,
                                                            "checkpoint_every_steps": 100})
  with pytest.raises(FloatingPointError, match=r"diverged at step [2-4]\b"):
    loop.train_and_evaluate(config, tmp_path / "run")


def test_wrong_layout_names_what_is_missing(tmp_path):
  (tmp_path / "data" / "scene_a").mkdir(parents=True)
  config = tiny_config(tmp_path / "data", tmp_path / "cache")
  with pytest.raises(DatasetLayoutError, match=r"lacks the scene folders \['scene_b'\]"):
    loop.train_and_evaluate(config, tmp_path / "run")
  assert not (tmp_path / "run").exists()
  with pytest.raises(DatasetLayoutError, match="not a folder"):
    loop.train_and_evaluate(tiny_config(tmp_path / "nowhere", tmp_path / "cache"),
                            tmp_path / "run")
  with pytest.raises(DatasetLayoutError, match="holds 0 fragment files"):
    fragments_lib.ThreeDMatchFragments(tmp_path / "data", ["scene_a"], cache_dir=tmp_path)


def test_missing_pose_and_unreadable_fragment_name_the_file(dataset_root, tmp_path):
  root = tmp_path / "data"
  write_scene(root, "scene_a", 1, [(0.9, 0.9), (1.3, 0.9)])
  (root / "scene_a" / "cloud_bin_1.info.txt").unlink()
  with pytest.raises(DatasetLayoutError, match=r"No pose for fragment .*cloud_bin_1"):
    fragments_lib.ThreeDMatchFragments(root, ["scene_a"], cache_dir=tmp_path)
  write_scene(root, "scene_b", 2, [(0.9, 0.9), (1.3, 0.9)])
  (root / "scene_b" / "cloud_bin_0.npz").write_bytes(b"not a zip archive")
  with pytest.raises(Exception, match=r"scene_b/cloud_bin_0\.npz"):
    fragments_lib.ThreeDMatchFragments(root, ["scene_b"], cache_dir=tmp_path)


def test_scene_without_overlapping_pairs_is_an_error(tmp_path):
  root = tmp_path / "data"
  write_scene(root, "far_apart", 4, [(0.7, 0.7), (2.3, 2.3)])
  config = tiny_config(root, tmp_path / "cache", **{"data.train_scenes": ("far_apart",)})
  with pytest.raises(ValueError, match=r"far_apart has no fragment pair with overlap above 30%"):
    loop.train_and_evaluate(config, tmp_path / "run")
  assert not (tmp_path / "run").exists()


_TWO_DEVICES = textwrap.dedent("""
    import sys
    import jax, numpy as np
    sys.path[:0] = {tests!r}
    from test_training import TINY_PRESET, tiny_config
    from spinnet_jax.training import loop
    assert jax.device_count() == 2, jax.devices()
    # Adam's first update is lr * g / (|g| + eps). With eps = 1 (and lr = 1, no weight decay) it
    # is a smooth function of the gradient, so comparing updates compares gradients. With the
    # default eps 1e-8 it blows the reduction-order noise of near-zero gradients up to +-lr.
    config = tiny_config({root!r}, {cache!r}, **{{"optim.eps": 1.0, "optim.learning_rate": 1.0,
                                                 "optim.weight_decay": 0.0}})
    rng = np.random.default_rng(0)
    offsets = lambda: (rng.normal(size=(4, 64, 3)) * 0.12).astype(np.float32)
    batch = dict(anchor_offsets=offsets(), positive_offsets=offsets(),
                 anchor_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2],
                 positive_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2])
    for b in (batch["anchor_offsets"], batch["positive_offsets"]):
      b[:, -1] = 0
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
      trainer = loop.Trainer(config, steps_per_epoch=10, devices=devices)
      before = jax.device_get(trainer.state["params"])
      state, metrics = trainer.train_step(trainer.state, trainer.device_batch(batch))
      update = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b),
                            jax.device_get(state["params"]), before)
      results.append((update, jax.device_get(state["batch_stats"]), float(metrics["loss"])))
    import json
    from jax.tree_util import keystr
    diffs, sizes = dict(), dict()
    for i, name in ((0, "update"), (1, "batch_stats")):
      one, two = jax.tree_util.tree_flatten_with_path(results[0][i])[0], jax.tree.leaves(results[1][i])
      for (path, a), b in zip(one, two):
        diffs[name + keystr(path)] = float(np.max(np.abs(a - b)))
        sizes[name + keystr(path)] = float(np.max(np.abs(a)))
    print("RESULT" + json.dumps(dict(diffs=diffs, sizes=sizes, loss=[results[0][2], results[1][2]])))
""")


@pytest.mark.slow
def test_one_step_on_two_devices_matches_one_device(dataset_root, tmp_path):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
             PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
  script = _TWO_DEVICES.format(tests=[str(REPO / "tests" / "training"), str(REPO / "tests")],
                               root=str(dataset_root),
                               cache=str(tmp_path / "cache"))
  result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=600, check=False)
  assert result.returncode == 0, result.stderr[-3000:]
  line = [l for l in result.stdout.splitlines() if l.startswith("RESULT")][0]
  report = json.loads(line[len("RESULT"):])
  assert abs(report["loss"][0] - report["loss"][1]) < 1e-6, report["loss"]
  diffs, sizes = report["diffs"], report["sizes"]
  # A convolution bias followed by BatchNorm has a true gradient of exactly zero (the
  # normalisation removes it): its update is float noise, which differs with the reduction order.
  # It must stay noise, far below the real updates.
  before_norm = lambda key: (key.startswith("update") and key.endswith("bias']")
                             and "norm" not in key and "['conv2d'][6]" not in key)
  noise = {k: v for k, v in diffs.items() if before_norm(k)}
  assert len(noise) == 1 + 4 + 6, sorted(noise)  # point layer, 3D convs, first six 2D convs
  largest = max(sizes[k] for k in diffs if k.startswith("update") and not before_norm(k))
  assert max(noise.values()) < 1e-3 * largest, (noise, largest)
  # Every other update (the gradient, scaled) agrees to 1e-4 of its own size, and so does every
  # running statistic: a device that saw the wrong rows or missed the other's negatives would
  # change them at the percent level.
  exact = {k: v / sizes[k] for k, v in diffs.items() if not before_norm(k) and sizes[k] > 0}
  assert max(exact.values()) < 1e-4, sorted(exact.items(), key=lambda kv: -kv[1])[:5]


def test_kitti_layout_batches_rotate_about_z_only(tmp_path):
  """KITTI odometry layout: pairs 10 m apart from the poses, positives spun about the Z axis."""
  root = tmp_path / "kitti"
  (root / "poses").mkdir(parents=True)
  velodyne = root / "sequences" / "00" / "velodyne"
  velodyne.mkdir(parents=True)
  (root / "sequences" / "00" / "calib.txt").write_text(
      "Tr: " + " ".join(map(str, np.eye(4)[:3].ravel())) + "\n")
  poses = np.tile(np.eye(4)[:3], (20, 1, 1))
  poses[:, 0, 3] = np.arange(20.0)  # 1 m per frame along x: frames 0 and 10 are a pair
  np.savetxt(root / "poses" / "00.txt", poses.reshape(20, 12))
  rng = np.random.default_rng(0)
  world = _surface(rng, size=16.0, spacing=0.12) - [0.0, 8.0, 1.0]
  for frame in (0, 10):
    local = world - [frame, 0.0, 0.0]
    local = local[np.linalg.norm(local, axis=1) < 12]
    np.column_stack([local, np.zeros(len(local))]).astype(np.float32).tofile(
        velodyne / f"{frame:06d}.bin")
  config = tiny_config(root, tmp_path / "cache", **{"data.dataset": "kitti",
                                                     "data.train_sequences": (0,),
                                                     "data.val_sequences": (0,)})
  train, _ = inputs.build_datasets(config)
  assert [p.name for p in train.pairs] == ["00/000000->000010"]
  preset = presets.get_preset("kitti").replace(name="tiny_kitti", elevation_rings=10,
                                               azimuth_sectors=8, points_per_voxel=4,
                                               points_per_patch=64)
  batches = data_lib.PatchBatches(train, preset, batch_size=4, pairs_per_batch=1, seed=0,
                                  rotation="z", positive_radius=0.2)
  batch = batches.batch(0)
  chex.assert_shape(batch["positive_offsets"], (4, 64, 3))
  transform = train.pairs[0].transform
  anchors_in_target = batch["anchor_keypoints"] @ transform[:3, :3].T + transform[:3, 3]
  # A rotation about Z keeps heights and distances to the Z axis: the positive matches the
  # anchor's ground-truth point in both, up to the correspondence radius.
  np.testing.assert_allclose(batch["positive_keypoints"][:, 2], anchors_in_target[:, 2], atol=0.2)
  np.testing.assert_allclose(np.linalg.norm(batch["positive_keypoints"][:, :2], axis=1),
                             np.linalg.norm(anchors_in_target[:, :2], axis=1), atol=0.2)
  assert np.max(np.abs(batch["positive_keypoints"][:, :2] - anchors_in_target[:, :2])) > 0.5


def test_init_from_a_saved_model_copies_its_weights(tmp_path):
  from spinnet_jax.descriptor import initialisation  # pylint: disable=g-import-not-at-top
  source = initialisation.random_spinnet(42)
  source.eval()
  path = checkpoints.save_model(model_lib.SpinNetModel(source, TINY_PRESET, "test"),
                                tmp_path / "weights")
  config = base.default_config("3dmatch")
  config.init_from = str(path)
  chex.assert_trees_all_equal(checkpoints.network_variables(loop.initial_network(config)),
                              checkpoints.network_variables(source))
  config.init_from = ""
  fresh = checkpoints.network_variables(loop.initial_network(config))
  assert not np.array_equal(jax.tree.leaves(fresh["params"])[0],
                            jax.tree.leaves(checkpoints.network_variables(source)["params"])[0])


@pytest.mark.parametrize("freeze", [False, True])
def test_freeze_batch_stats_keeps_the_running_averages(dataset_root, tmp_path, freeze):
  config = tiny_config(dataset_root, tmp_path / "cache", freeze_batch_stats=freeze)
  trainer = loop.Trainer(config, steps_per_epoch=10, devices=jax.devices()[:1])
  before = jax.device_get(trainer.state)
  rng = np.random.default_rng(0)
  offsets = lambda: (rng.normal(size=(4, 64, 3)) * 0.12).astype(np.float32)
  batch = dict(anchor_offsets=offsets(), positive_offsets=offsets(),
               anchor_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2],
               positive_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2])
  state, _ = trainer.train_step(trainer.state, trainer.device_batch(batch))
  state = jax.device_get(state)
  stats_equal = jax.tree.leaves(jax.tree.map(np.array_equal, before["batch_stats"],
                                             state["batch_stats"]))
  params_equal = jax.tree.leaves(jax.tree.map(np.array_equal, before["params"], state["params"]))
  assert all(stats_equal) == freeze
  assert not any(params_equal)


def test_learning_rate_and_epoch_length_are_inputs_of_one_compiled_step(dataset_root, tmp_path):
  """Another rate, decay or epoch length runs the same program (the schedule's numbers are inputs
  of the train step, not constants in it), and the step applies the rate it is given."""
  rng = np.random.default_rng(0)
  offsets = lambda: (rng.normal(size=(4, 64, 3)) * 0.12).astype(np.float32)
  batch = dict(anchor_offsets=offsets(), positive_offsets=offsets(),
               anchor_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2],
               positive_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2])
  texts, moved = [], []
  for rate, decay, steps_per_epoch in ((1e-3, 0.5, 6), (0.1, 0.25, 10)):
    config = tiny_config(dataset_root, tmp_path / "cache", **{"optim.learning_rate": rate,
                                                              "optim.decay_factor": decay})
    trainer = loop.Trainer(config, steps_per_epoch=steps_per_epoch, devices=jax.devices()[:1])
    device_batch = trainer.device_batch(batch)
    texts.append(trainer.train_step.lower(trainer.state, device_batch).as_text())
    before = jax.device_get(trainer.state["params"])
    state, metrics = trainer.train_step(trainer.state, device_batch)
    assert float(metrics["learning_rate"]) == np.float32(rate)
    # Adam's first step moves every weight of nonzero gradient by about the rate (m / sqrt(v)).
    moved.append(max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(
        jax.tree.leaves(before), jax.tree.leaves(jax.device_get(state["params"])))))
  assert texts[0] == texts[1], "the schedule's numbers were compiled into the train step"
  np.testing.assert_allclose(moved, [1e-3, 0.1], rtol=0.05)


def _published_config(name: str) -> ml_collections.ConfigDict:
  """configs/<name>.py, loaded as train.py loads it."""
  from helpers import load_file  # pylint: disable=g-import-not-at-top
  return load_file(REPO / "configs" / f"{name}.py", f"config_{name}").get_config()


def test_3dmatch_config_batches_span_the_pairs_as_published(dataset_root, tmp_path):
  """Published: 20 fixed patches per pair, shuffled pools, so a batch of 76 mixes ~76 pairs."""
  config = _published_config("3dmatch")
  d = config.data
  assert (config.batch_size, d.batch_mode, d.anchors_per_pair, d.pool_pairs) == (76, "pool", 20,
                                                                                 2000)
  dataset = fragments_lib.ThreeDMatchFragments(dataset_root, ["scene_a", "scene_b"],
                                          cache_dir=tmp_path)
  batches = data_lib.PatchBatches(
      dataset, TINY_PRESET, batch_size=config.batch_size, pairs_per_batch=d.pairs_per_batch,
      seed=0, anchors_per_pair=d.anchors_per_pair, pool_pairs=d.pool_pairs)
  assert batches.steps_per_epoch == len(dataset.pairs) * 20 // 76
  spans = [len(batches.pairs_of_step(step)) for step in range(batches.steps_per_epoch)]
  # All the fixture's pairs (12 x 20 slots, 76 drawn) rather than the "pairs" mode's 4.
  assert min(spans) >= len(dataset.pairs) - 1 > d.pairs_per_batch, spans
  slots = batches.pool.slots(0)
  # A pair's anchors are fixed: the same slot gives the same anchor in a later batch. Rows are
  # built one at a time here (multi-host style) to keep the test fast.
  later = next(s for s in range(1, 40) if set(batches.pool.slots(s)) & set(slots))
  shared = sorted(set(batches.pool.slots(later)) & set(slots))[0]
  row0 = int(np.flatnonzero(slots == shared)[0])
  row1 = int(np.flatnonzero(batches.pool.slots(later) == shared)[0])
  first = batches.batch(0, rows=slice(row0, row0 + 1))
  chex.assert_shape(first["anchor_offsets"], (1, 64, 3))
  np.testing.assert_array_equal(batches.batch(later, rows=slice(row1, row1 + 1))[
      "anchor_keypoints"], first["anchor_keypoints"])
  pairs_mode = data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=76, pairs_per_batch=4,
                                     seed=0)
  assert len(pairs_mode.pairs_of_step(0)) == 4


def test_pool_schedule_serves_each_slot_once_per_cycle_with_leftovers_carried():
  from spinnet_jax.training import pool  # pylint: disable=g-import-not-at-top
  schedule = pool.PoolSchedule(23, anchors_per_pair=20, pool_pairs=5, batch_size=76,
                               shuffle=True, seed=1)
  cycle = schedule._cycle_batches  # pylint: disable=protected-access
  served = np.concatenate([schedule.slots(s) for s in range(cycle)])
  assert len(set(served.tolist())) == len(served)  # no slot twice within a cycle
  # Only the last pool's leftovers (< one batch) are dropped; earlier ones join the next pool.
  assert 23 * 20 - len(served) < 76
  np.testing.assert_array_equal(schedule.slots(cycle + 2), pool.PoolSchedule(
      23, anchors_per_pair=20, pool_pairs=5, batch_size=76, shuffle=True, seed=1).slots(cycle + 2))
  assert not np.array_equal(schedule.slots(cycle), schedule.slots(0))  # reshuffled next cycle
  unshuffled = pool.PoolSchedule(23, anchors_per_pair=20, pool_pairs=5, batch_size=76,
                                 shuffle=False, seed=1)
  np.testing.assert_array_equal(unshuffled.slots(0), np.arange(76))
  assert unshuffled.pairs_of_step(0) == [0, 1, 2, 3]  # validation: consecutive pairs
  assert len(schedule.pairs_of_step(0)) == 5  # every pair of the first pool of 5
  with pytest.raises(ValueError, match="fewer patches than one batch"):
    pool.PoolSchedule(2, anchors_per_pair=20, pool_pairs=5, batch_size=76, shuffle=True, seed=0)


def test_pool_schedule_over_files_of_other_sizes_locates_each_slot():
  from spinnet_jax.training import pool  # pylint: disable=g-import-not-at-top
  schedule = pool.PoolSchedule(10, anchors_per_pair=1, batch_size=2, shuffle=True, seed=0,
                               file_sizes=[3, 5, 2])
  files, rows = schedule.locate(np.arange(10))
  np.testing.assert_array_equal(files, [0, 0, 0, 1, 1, 1, 1, 1, 2, 2])
  np.testing.assert_array_equal(rows, [0, 1, 2, 0, 1, 2, 3, 4, 0, 1])
  with pytest.raises(ValueError, match="one of them"):
    pool.PoolSchedule(10, anchors_per_pair=1, batch_size=2, shuffle=True, seed=0, pool_pairs=5,
                      file_sizes=[3, 5, 2])


def test_a_training_step_from_a_loaded_model_leaves_the_cached_one_unchanged(
    dataset_root, tmp_path, weights_home):
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  cached = spinnet_jax.load_pretrained("3dmatch")
  before = jax.tree.map(lambda x: np.array(x, copy=True), cached.params)
  config = tiny_config(dataset_root, tmp_path / "cache", init_from="3dmatch")
  trainer = loop.Trainer(config, steps_per_epoch=10, devices=jax.devices()[:1])
  chex.assert_trees_all_equal(trainer.state["params"],
                              checkpoints.network_variables(cached.network)["params"])
  rng = np.random.default_rng(0)
  offsets = lambda: (rng.normal(size=(4, 64, 3)) * 0.12).astype(np.float32)
  batch = dict(anchor_offsets=offsets(), positive_offsets=offsets(),
               anchor_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2],
               positive_keypoints=rng.normal(size=(4, 3)).astype(np.float32) + [0, 0, 2])
  state, _ = trainer.train_step(trainer.state, trainer.device_batch(batch))  # donates its input
  assert not all(jax.tree.leaves(jax.tree.map(np.array_equal, jax.device_get(state["params"]),
                                              checkpoints.network_variables(cached.network)[
                                                  "params"])))
  again = spinnet_jax.load_pretrained("3dmatch")
  assert again is cached
  chex.assert_trees_all_equal(jax.tree.map(np.asarray, again.params), before)


@pytest.mark.slow
def test_validation_runs_once_per_epoch_and_snapshots_every_half_epoch(dataset_root, tmp_path):
  # The published trainer evaluates once per epoch (evaluate_interval 1) and snapshots every
  # half epoch; only validated steps can be chosen as the best.
  config = tiny_config(dataset_root, tmp_path / "cache", steps_per_epoch=4, num_train_steps=8,
                       checkpoint_every_steps=-1, keep_checkpoints=10)
  loop.train_and_evaluate(config, tmp_path / "run")
  records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text()
             .splitlines()]
  assert [r["step"] for r in records if "val_loss" in r] == [4, 8]
  with checkpoints.TrainCheckpoints(tmp_path / "run") as manager:
    assert manager.all_steps() == [2, 4, 6, 8]
  assert checkpoints.best_step(tmp_path / "run") in (4, 8)


def test_anchors_of_a_pair_are_distinct_even_when_it_has_few(dataset_root, tmp_path):
  dataset = fragments_lib.ThreeDMatchFragments(dataset_root, ["scene_a"], cache_dir=tmp_path)
  batches = data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=4, pairs_per_batch=2, seed=0)
  pair = min(dataset.pairs, key=lambda p: p.overlap)
  source = batches.fragment(pair.source_key)
  moved = source.points @ pair.transform[:3, :3].T + pair.transform[:3, 3]
  _, distance = batches.fragment(pair.target_key).nearest(moved)
  hits = int(np.sum(distance < batches.positive_radius))
  # Asking for every overlapping point gives each exactly once (draws with replacement, or
  # repeated draws of one point, would make a row its own twin's hardest negative).
  anchors, positives = batches._correspondences(  # pylint: disable=protected-access
      pair, hits, np.random.default_rng(0))
  assert len(np.unique(anchors, axis=0)) == hits == len(anchors)
  np.testing.assert_allclose(
      np.linalg.norm(anchors @ pair.transform[:3, :3].T + pair.transform[:3, 3] - positives,
                     axis=1).max(), 0, atol=batches.positive_radius)
  with pytest.raises(ValueError, match=f"only {hits} source points have a target point"):
    batches._correspondences(  # pylint: disable=protected-access
        pair, hits + 1, np.random.default_rng(0))
