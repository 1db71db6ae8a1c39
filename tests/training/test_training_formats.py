"""Training from the data users download: SpinNet's released patch pickles and the Predator /
GeoTransformer 3DMatch layout, on fixtures the tests write in exactly those formats.

The fixtures come from the tiny raw-layout data set of test_training.py: its fragments saved as
legacy torch `.pth` files with the pairs listed the way Predator's `train_info.pkl` and
GeoTransformer's `metadata/train.pkl` list them, and patches cut from its pairs stored as the
official `<split>/<split>_anc&pos_<P>_<n>_<F>_<index>.pkl` files.
"""

from __future__ import annotations

import pathlib
import pickle
import subprocess
import sys

import chex
import numpy as np
import pytest

import helpers
from spinnet_jax.errors import InputError
from spinnet_jax.training import data as data_lib
from spinnet_jax.training import fragments as fragments_lib
from spinnet_jax.training import loop, patch_files, predator
from test_training import REPO, TINY_PRESET, _step_variables, tiny_config, write_tiny_dataset

SCENES = {"train": ("scene_a", "scene_b"), "val": ("scene_val",)}


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
  """(raw fragment root, overlap cache, {split: ThreeDMatchFragments})."""
  root = write_tiny_dataset(tmp_path_factory.mktemp("raw"))
  cache = tmp_path_factory.mktemp("overlap")
  return root, cache, {split: fragments_lib.ThreeDMatchFragments(root, scenes, cache_dir=cache)
                       for split, scenes in SCENES.items()}


def _nearest_distance(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
  """Distance from each query to its nearest point (brute force: the fixture's clouds are small)."""
  return np.concatenate([np.sqrt(np.min(np.sum((chunk[:, None] - points[None]) ** 2, -1), 1))
                         for chunk in np.array_split(queries, max(1, len(queries) // 256))])


def _fragment_pose(root, scene: str, name: str) -> np.ndarray:
  """The fragment-to-scene pose the fixture wrote (`cloud_bin_<i>.info.txt`: a header, then 4x4)."""
  return np.loadtxt(root / scene / f"{name}.info.txt", skiprows=1)


def geotransformer_entry(root, scene: str, ref: str, src: str, overlap: float) -> dict:
  """One entry of GeoTransformer's metadata/<split>.pkl, written as its own loader reads it.

  From qinzheng93/GeoTransformer at 73e1439a7a61cced595b67712f70e472bcbf76a4,
  geotransformer/datasets/registration/threedmatch/dataset.py (ThreeDMatchPairDataset):
  lines 105-106 load metadata['pcd0'] as ref_points and metadata['pcd1'] as src_points (paths
  under <root>/data, line 36); lines 96-97 make frag_id0 the ref frame and frag_id1 the src
  frame; lines 101-102 and 124 build transform = [rotation | translation] from
  metadata['rotation'] and metadata['translation'] unchanged; the docstring at line 71 states
  ref_points = src_points @ rotation.T + translation; line 128 draws the ground-truth
  correspondences with get_correspondences(ref_points, src_points, transform, radius), which
  (geotransformer/utils/registration.py) moves src_points with apply_transform
  (geotransformer/utils/pointcloud.py lines 43-46: points @ rotation.T + translation) and matches
  them to ref_points. So (rotation, translation) maps pcd1 (src) into pcd0's (ref) frame. Its
  3DMatch lists name the lower fragment number first (frag_id0 0, frag_id1 6 in
  7-scenes-redkitchen); so does this fixture: ref = cloud_bin_i, src = cloud_bin_j, i < j.

  The transform comes from the poses the fixture wrote, not from the pairs the code lists:
  x_scene = P_src x_src = P_ref x_ref, so x_ref = P_ref^-1 P_src x_src.
  """
  ref_to_scene, src_to_scene = (_fragment_pose(root, scene, name) for name in (ref, src))
  src_to_ref = np.linalg.inv(ref_to_scene) @ src_to_scene
  return {"pcd0": f"train/{scene}/{ref}.pth", "pcd1": f"train/{scene}/{src}.pth",
          "rotation": src_to_ref[:3, :3].copy(), "translation": src_to_ref[:3, 3].copy(),
          "overlap": np.float64(overlap), "scene_name": scene,
          "frag_id0": int(ref.split("_")[-1]), "frag_id1": int(src.split("_")[-1])}


def _apply_transform(points: np.ndarray, rotation, translation) -> np.ndarray:
  """GeoTransformer's apply_transform (pointcloud.py lines 43-46)."""
  return points @ np.asarray(rotation).T + np.asarray(translation)


def _listed_cloud(dataset, entry: dict, key: str) -> np.ndarray:
  """The raw fragment a GeoTransformer entry names under `key` ('pcd0' or 'pcd1')."""
  return dataset.load_points((entry["scene_name"], pathlib.PurePosixPath(entry[key]).stem))


@pytest.fixture(scope="module")
def layouts(raw, tmp_path_factory):
  """GeoTransformer's data/3DMatch and Predator's data folder + configs/indoor, same fragments."""
  root, _, sets = raw
  geo = tmp_path_factory.mktemp("geotransformer") / "3DMatch"
  pred = tmp_path_factory.mktemp("predator")
  for split, dataset in sets.items():
    for (scene, name) in dataset.files:
      points = dataset.load_points((scene, name)).astype(np.float64)
      for folder in (geo / "data" / "train", pred / "data" / "train"):
        (folder / scene).mkdir(parents=True, exist_ok=True)
        helpers.legacy_torch_save(folder / scene / f"{name}.pth", points)
    pairs = dataset.pairs
    # The overlapping fragment pairs, each listed lower number first (GeoTransformer's ref).
    listed = sorted((p.scene, *sorted((p.source, p.target), key=lambda n: int(n.split("_")[-1])),
                     p.overlap) for p in pairs)
    listing = [geotransformer_entry(root, scene, ref, src, overlap)
               for scene, ref, src, overlap in listed]
    for entry in listing:  # the listing holds as GeoTransformer defines it: ref = src @ R.T + t
      ref, src = (_listed_cloud(dataset, entry, key) for key in ("pcd0", "pcd1"))
      moved = _apply_transform(src, entry["rotation"], entry["translation"])
      assert np.mean(_nearest_distance(ref, moved) < 0.03) > 0.3, entry["pcd1"]
    (geo / "metadata").mkdir(parents=True, exist_ok=True)
    with open(geo / "metadata" / f"{split}.pkl", "wb") as f:
      pickle.dump(listing, f)
    info = {"src": [f"train/{p.scene}/{p.source}.pth" for p in pairs],
            "tgt": [f"train/{p.scene}/{p.target}.pth" for p in pairs],
            "rot": np.stack([p.transform[:3, :3] for p in pairs]),
            "trans": np.stack([p.transform[:3, 3:] for p in pairs]),
            "overlap": np.array([p.overlap for p in pairs])}
    (pred / "configs" / "indoor").mkdir(parents=True, exist_ok=True)
    with open(pred / "configs" / "indoor" / f"{split}_info.pkl", "wb") as f:
      pickle.dump(info, f)
  return geo, pred


def test_both_layouts_list_the_raw_pairs_with_their_transforms(raw, layouts):
  _, _, sets = raw
  geo, pred = layouts
  for split in ("train", "val"):
    from_geo = predator.PredatorPairs(geo, split)
    from_pred = predator.PredatorPairs(pred / "data", split, metadata=str(
        pred / "configs" / "indoor" / "train_info.pkl"))
    assert (from_geo.layout, from_pred.layout) == ("geotransformer", "predator")
    # Predator's list is the raw pairs (cloud_bin_i -> cloud_bin_j); GeoTransformer's lists each
    # the other way round: its src, pcd1 = cloud_bin_j, is mapped into pcd0 = cloud_bin_i.
    assert [p.name for p in from_pred.pairs] == [p.name for p in sets[split].pairs]
    for ours, truth in zip(from_pred.pairs, sets[split].pairs):
      np.testing.assert_allclose(ours.transform, truth.transform, atol=1e-12)
    raw_pairs = {(p.scene, p.source, p.target): p for p in sets[split].pairs}
    assert sorted((p.scene, p.target, p.source) for p in from_geo.pairs) == sorted(raw_pairs)
    for ours in from_geo.pairs:
      truth = raw_pairs[(ours.scene, ours.target, ours.source)]
      np.testing.assert_allclose(ours.transform, np.linalg.inv(truth.transform), atol=1e-12)
    for dataset in (from_geo, from_pred):
      key = dataset.pairs[0].source_key
      np.testing.assert_allclose(dataset.load_points(key), sets[split].load_points(key), atol=1e-6)


def test_geotransformer_positives_correspond_under_the_listed_transform(raw, layouts):
  """Anchors come from pcd1 (src), positives from pcd0 (ref), and they coincide under the listed
  (rotation, translation) as GeoTransformer's loader applies it, not under its inverse."""
  _, _, sets = raw
  geo, _ = layouts
  with open(geo / "metadata" / "train.pkl", "rb") as f:
    listing = pickle.load(f)
  dataset = predator.PredatorPairs(geo, "train")
  assert len(dataset.pairs) == len(listing)  # every fixture pair is above 30 % overlap
  batches = data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=4, pairs_per_batch=1, seed=0,
                                  rotation="none")
  radius = batches.positive_radius
  for step in range(3):
    [index] = batches.pairs_of_step(step)
    entry, batch = listing[index], batches.batch(step)
    anchors, positives = batch["anchor_keypoints"], batch["positive_keypoints"]
    src, ref = (_listed_cloud(sets["train"], entry, key) for key in ("pcd1", "pcd0"))
    assert _nearest_distance(anchors, src).max() < 1e-5, entry  # anchors are points of src
    assert _nearest_distance(positives, ref).max() < 1e-5, entry  # positives of ref
    rotation, translation = entry["rotation"], entry["translation"]
    moved = _apply_transform(anchors, rotation, translation)
    assert np.linalg.norm(moved - positives, axis=1).max() < radius, entry
    # The inverse transform (what reading pcd0 -> pcd1 would take) puts them decimetres apart.
    inverse = _apply_transform(anchors, rotation.T, -rotation.T @ translation)
    assert np.linalg.norm(inverse - positives, axis=1).min() > 3 * radius, entry


def test_predator_batches_equal_the_raw_layouts_batches(raw, layouts):
  _, _, sets = raw
  _, pred = layouts
  make = lambda dataset: data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=4,
                                               pairs_per_batch=2, seed=3)
  from_pred = predator.PredatorPairs(pred / "data", "train", metadata=str(
      pred / "configs" / "indoor" / "train_info.pkl"))
  chex.assert_trees_all_close(make(from_pred).batch(1), make(sets["train"]).batch(1), atol=1e-6)


def test_min_overlap_filters_the_listed_pairs(layouts):
  geo, _ = layouts
  listed = predator.PredatorPairs(geo, "train", min_overlap=0.0)
  overlaps = sorted(p.overlap for p in listed.pairs)
  kept = predator.PredatorPairs(geo, "train", min_overlap=overlaps[1])
  assert len(kept.pairs) == len(listed.pairs) - 2
  with pytest.raises(InputError, match="no pair has an overlap above"):
    predator.PredatorPairs(geo, "train", min_overlap=1.0)


def write_patch_files(folder, split: str, patches: list[np.ndarray], pairs_per_file: list[int],
                      per_pair: int, num_fragments: int = 7) -> None:
  """The official layout: files named by the cumulative pair count, a poses file beside them."""
  folder.mkdir(parents=True, exist_ok=True)
  points = patches[0].shape[0]
  first, total = 0, 0
  for pairs in pairs_per_file:
    total += pairs
    chunk = patches[first:first + pairs * per_pair]
    first += pairs * per_pair
    with open(folder / f"{split}_anc&pos_{per_pair}_{points}_{num_fragments}_{total}.pkl",
              "wb") as f:
      pickle.dump(list(chunk), f)
  with open(folder / f"{split}_poses_{per_pair}_{points}_{num_fragments}.pkl", "wb") as f:
    pickle.dump([np.eye(4) for _ in range(total)], f)


def official_order(sizes: list[int], batch_size: int, num_items: int) -> list[int]:
  """The patches the published dataset.py serves (drop_last, no shuffle), by global index.

  Written from `ThreeDMatchDataset.__getitem__`: one item per call from the current pool; when
  no more than (pool size % batch) remain, the next file is loaded and the remainder appended to
  it; after the last file the first is loaded again and the remainder dropped.
  """
  starts = np.cumsum([0] + sizes)
  files = [list(range(starts[f], starts[f + 1])) for f in range(len(sizes))]
  current, pool = 0, list(files[0])
  remaining = list(range(len(pool)))
  served = []
  for _ in range(num_items):
    served.append(pool[remaining.pop(0)])
    if len(remaining) <= len(pool) % batch_size:
      current += 1
      if current < len(files):
        pool = list(files[current]) + [pool[i] for i in remaining]
      else:
        current, pool = 0, list(files[0])
      remaining = list(range(len(pool)))
  return served


def _numbered_patches(count: int, points: int = 64) -> list[np.ndarray]:
  """Patches whose last row (the keypoint) carries the patch's number in x."""
  rng = np.random.default_rng(0)
  out = []
  for i in range(count):
    patch = rng.normal(scale=0.1, size=(points, 6)).astype(np.float32)
    patch[-1] = [i, 0, 2, i, 0, 2]
    out.append(patch)
  return out


def test_patch_files_are_served_in_the_official_order(tmp_path):
  sizes_pairs, per_pair, batch = [3, 2, 2], 4, 5  # files of 12, 8, 8 patches
  patches = _numbered_patches(sum(sizes_pairs) * per_pair)
  write_patch_files(tmp_path / "train", "train", patches, sizes_pairs, per_pair)
  files = patch_files.ReleasedPatchFiles(tmp_path, "train")
  assert files.sizes == [12, 8, 8] and files.num_patches == 28
  batches = patch_files.PatchFileBatches(files, batch_size=batch, points_per_patch=64,
                                         shuffle=False, seed=0)
  assert batches.steps_per_epoch == 28 // batch
  steps = 3 * batches.steps_per_epoch  # several cycles over the files
  served = np.concatenate([batches.batch(s)["anchor_keypoints"][:, 0] for s in range(steps)])
  assert served.astype(int).tolist() == official_order(files.sizes, batch, steps * batch)
  one = batches.batch(0)
  np.testing.assert_array_equal(one["anchor_offsets"][1], patches[1][:, :3] - patches[1][-1, :3])
  np.testing.assert_array_equal(one["positive_keypoints"][2], patches[2][-1, 3:])
  shuffled = patch_files.PatchFileBatches(files, batch_size=batch, points_per_patch=64,
                                          shuffle=True, seed=0)
  cycle = np.concatenate([shuffled.batch(s)["anchor_keypoints"][:, 0] for s in range(5)])
  assert len(set(cycle.tolist())) == len(cycle)  # no patch twice in one pass over the files
  assert sorted(cycle.tolist()) != cycle.tolist()


def test_a_patch_file_that_runs_code_or_is_malformed_is_refused(tmp_path):
  patches = _numbered_patches(8)
  write_patch_files(tmp_path / "train", "train", patches, [1, 1], 4)
  files = patch_files.ReleasedPatchFiles(tmp_path, "train")

  class Evil:
    def __reduce__(self):
      return (print, ("this pickle ran code",))

  with open(files.files[0], "wb") as f:
    pickle.dump([Evil()], f)
  with pytest.raises(InputError, match="not allowed") as e:
    files.load(0)
  assert str(files.files[0]) in str(e.value) and "\n" not in str(e.value)
  files.files[1].write_bytes(files.files[1].read_bytes()[:100])  # truncated
  with pytest.raises(InputError, match="not a readable SpinNet patch file") as e:
    files.load(1)
  assert str(files.files[1]) in str(e.value)
  with open(files.files[1], "wb") as f:
    pickle.dump([np.zeros((64, 3))] * 4, f)  # anchors only
  with pytest.raises(InputError, match=r"patch 0 is \(64, 3\), expected a \(64, 6\)"):
    files.load(1)
  with pytest.raises(InputError, match="points_per_patch=64"):
    patch_files.PatchFileBatches(files, batch_size=4, points_per_patch=32, shuffle=False, seed=0)


def test_a_metadata_pickle_with_code_names_the_file(layouts, tmp_path):
  evil = tmp_path / "3DMatch"
  (evil / "metadata").mkdir(parents=True)
  with open(evil / "metadata" / "train.pkl", "wb") as f:
    pickle.dump({"src": [print]}, f)
  with pytest.raises(InputError, match=r"train\.pkl.*builtins\.print is not allowed"):
    predator.PredatorPairs(evil, "train")
  with open(evil / "metadata" / "train.pkl", "wb") as f:
    pickle.dump({"src": []}, f)
  with pytest.raises(InputError, match="expected GeoTransformer's metadata"):
    predator.PredatorPairs(evil, "train")


def _patch_root(raw, tmp_path):
  """The tiny data set's pairs as released patch files (20 patches per pair, pool batches)."""
  _, _, sets = raw
  root = tmp_path / "patches"
  for split, dataset in sets.items():
    batches = data_lib.PatchBatches(dataset, TINY_PRESET, batch_size=4, pairs_per_batch=2,
                                    seed=5, anchors_per_pair=4, pool_pairs=100, shuffle=False)
    patches = []
    for step in range(batches.steps_per_epoch):
      b = batches.batch(step)
      anchors = b["anchor_offsets"] + b["anchor_keypoints"][:, None]
      positives = b["positive_offsets"] + b["positive_keypoints"][:, None]
      # Absolute coordinates with the keypoint in the last row, as the released files hold them.
      patches += list(np.concatenate([anchors, positives], axis=2))
    pairs = len(patches) // 4
    write_patch_files(root / split, split, patches[:pairs * 4], [pairs - pairs // 2, pairs // 2]
                      if pairs > 1 else [pairs], 4)
  return root


@pytest.mark.slow
@pytest.mark.parametrize("data_format", ["spinnet_patches", "geotransformer", "predator"])
def test_each_format_trains_and_resumes_exactly(raw, layouts, tmp_path, data_format):
  root, cache, _ = raw
  geo, pred = layouts
  overrides = {"spinnet_patches": {"data.format": "spinnet_patches",
                                   "data.root": str(_patch_root(raw, tmp_path)) if
                                   data_format == "spinnet_patches" else ""},
               "geotransformer": {"data.format": "predator", "data.root": str(geo)},
               "predator": {"data.format": "predator", "data.root": str(pred / "data"),
                            "data.metadata": str(pred / "configs" / "indoor" /
                                                 "train_info.pkl")}}[data_format]
  config = lambda **more: tiny_config(root, cache, **overrides, **more)
  whole = loop.train_and_evaluate(config(), tmp_path / "whole")
  assert whole["steps"] == 4 and np.isfinite([v for _, v in whole["train_losses"]]).all()
  loop.train_and_evaluate(config(num_train_steps=2), tmp_path / "split")
  resumed = loop.train_and_evaluate(config(), tmp_path / "split")
  assert resumed["start_step"] == 2
  chex.assert_trees_all_equal(_step_variables(tmp_path / "whole", 4),
                              _step_variables(tmp_path / "split", 4))


def test_train_py_refuses_a_malicious_pickle_in_one_line(tmp_path):
  root = tmp_path / "3DMatch"
  (root / "metadata").mkdir(parents=True)
  with open(root / "metadata" / "train.pkl", "wb") as f:
    pickle.dump([print], f)
  done = subprocess.run(
      [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "3dmatch.py"),
       "--config.data.format=predator", f"--config.data.root={root}",
       f"--workdir={tmp_path / 'run'}"], capture_output=True, text=True, timeout=300,
      check=False, cwd=REPO)
  assert done.returncode == 2, done.stderr[-2000:]
  errors = [line for line in done.stderr.splitlines() if "error" in line.lower()]
  assert len(errors) == 1 and str(root / "metadata" / "train.pkl") in errors[0], done.stderr
  assert "not allowed" in errors[0]
  assert not (tmp_path / "run").exists()
