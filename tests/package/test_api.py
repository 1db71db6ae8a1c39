"""The public API: describe / describe_patches / make_describe_fn, and bad input."""

from __future__ import annotations

import logging
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spinnet_jax
from spinnet_jax.descriptor import batching
from spinnet_jax.descriptor import compilation
from spinnet_jax.descriptor import programs
from helpers import random_model, random_rotation, small_preset, surface_cloud

PRESET = small_preset("3dmatch", points_per_patch=256)


@pytest.fixture(scope="module")
def model():
  return random_model(PRESET, seed=1)


@pytest.fixture(scope="module")
def cloud():
  return surface_cloud(np.random.default_rng(0), 3000, 0.5)


def test_describe_shapes_types_and_normalisation(model, cloud):
  out = spinnet_jax.describe(cloud, cloud[:5], model=model)
  assert isinstance(out, np.ndarray) and out.shape == (5, 32) and out.dtype == np.float32
  np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
  raw = spinnet_jax.describe(cloud, cloud[:5], model=model, normalize=False)
  np.testing.assert_allclose(raw / np.linalg.norm(raw, axis=1, keepdims=True), out, atol=1e-5)
  as_jax = spinnet_jax.describe(jnp.asarray(cloud, jnp.float32), cloud[:5], model=model)
  assert isinstance(as_jax, jax.Array)


def test_describe_is_reproducible_and_batch_independent(model, cloud):
  a = spinnet_jax.describe(cloud, cloud[:6], model=model, seed=5, batch_size=4)
  b = spinnet_jax.describe(cloud, cloud[:6], model=model, seed=5, batch_size=8)
  np.testing.assert_allclose(a, b, atol=1e-5)
  c = spinnet_jax.describe(cloud, cloud[:6], model=model, seed=6)
  assert np.abs(a - c).max() > 1e-4, "another seed draws other patches"


def test_make_describe_fn_matches_describe_under_jit_and_vmap(model, cloud):
  fn = spinnet_jax.make_describe_fn(model, batch_size=4)
  points = jnp.asarray(cloud, jnp.float32)
  key = jax.random.key(0)
  jitted = jax.jit(fn)(points, points[:6], key)
  np.testing.assert_allclose(np.asarray(jitted),
                             spinnet_jax.describe(cloud, cloud[:6], model=model), atol=2e-5)
  batched = jax.jit(jax.vmap(fn, in_axes=(0, 0, None)))(
      jnp.stack([points, points]), jnp.stack([points[:6], points[6:12]]), key)
  np.testing.assert_allclose(np.asarray(batched[0]), np.asarray(jitted), atol=2e-5)
  assert batched.shape == (2, 6, 32)


def test_a_cloud_of_a_new_size_compiles_nothing_within_its_bucket(model):
  """Every step of the eager describe runs in programs compiled per cloud bucket: clouds of sizes
  not seen before, inside a bucket already compiled (2,048 rows), compile nothing. Before, the
  scan order's sort compiled for each size (0.3-0.7 s on the 2-core EPYC), and so did the gather
  into scan order and the padding."""
  rng = np.random.default_rng(11)
  clouds = [surface_cloud(rng, size, 0.5) for size in (1500, 1501, 1733)]
  spinnet_jax.describe(clouds[0], clouds[0][:5], model=model)
  compiled = []

  def listener(event, duration, **kwargs):
    del duration, kwargs
    if event == "/jax/core/compile/backend_compile_duration":
      compiled.append(event)

  jax.monitoring.register_event_duration_secs_listener(listener)
  try:
    for points in clouds[1:]:
      spinnet_jax.describe(points, points[:5], model=model)
  finally:
    jax.monitoring.unregister_event_duration_listener(listener)
  assert not compiled, f"{len(compiled)} programs compiled for clouds of a compiled bucket"


def test_the_bucketed_scan_order_is_jax_random_permutation():
  """One program per bucket draws `jax.random.permutation(key, N)` exactly: sizes at the edges of
  buckets and of the permutation's sorting rounds (one round up to 1,625 rows, two above)."""
  key = jax.random.key(7)
  for size in (1, 33, 1500, 1625, 1626, 2049, 8193, 20_000):
    np.testing.assert_array_equal(batching.scan_order(size, key),
                                  np.asarray(jax.random.permutation(key, size)), err_msg=size)


def test_translation_with_the_sensor_leaves_descriptors_unchanged(cloud):
  """UTM-like offsets in float64 lose no precision when the sensor moves with the cloud."""
  for preset in (PRESET, small_preset("kitti", points_per_patch=256)):
    model = random_model(preset, seed=2)
    small = cloud[np.linalg.norm(cloud - cloud[0], axis=1) < 0.2]  # every point well inside R
    shift = np.array([431_234.5, 5_123_456.25, 78.0])
    plain = spinnet_jax.describe(small, small[:4], model=model)
    moved = spinnet_jax.describe(small + shift, small[:4] + shift, model=model, sensor=shift)
    np.testing.assert_allclose(moved, plain, atol=1e-5)


def test_rotation_about_the_sensor_keeps_descriptors_close(model, cloud):
  rotation = random_rotation(np.random.default_rng(3))
  plain = spinnet_jax.describe(cloud, cloud[:8], model=model)
  turned = spinnet_jax.describe(cloud @ rotation.T, cloud[:8] @ rotation.T, model=model)
  assert np.mean(np.sum(plain * turned, axis=1)) > 0.99


def test_describe_patches_matches_describe_on_the_same_patches(model, cloud):
  from spinnet_jax.descriptor import patches  # pylint: disable=g-import-not-at-top
  offsets, _ = patches.extract_patches(cloud, cloud[:3], PRESET, seed=0)
  absolute = np.asarray(offsets) + cloud[:3, None, :].astype(np.float32)
  absolute[:, -1] = cloud[:3]
  via_patches = spinnet_jax.describe_patches(absolute, model=model)
  np.testing.assert_allclose(via_patches, spinnet_jax.describe(cloud, cloud[:3], model=model),
                             atol=1e-4)


@pytest.mark.parametrize("points,keypoints,message", [
    (np.zeros((10, 2)), np.zeros((1, 3)), "shape \\(N, 3\\)"),
    (np.zeros((0, 3)), np.zeros((1, 3)), "empty"),
    (np.array([[0, 0, np.nan]] * 5), np.zeros((1, 3)), "NaN"),
    (np.zeros((10, 3)), np.zeros((3,)), "keypoints must have shape"),
    (np.zeros((10, 3)), np.array([[np.inf, 0, 0]]), "NaN or Inf"),
])
def test_bad_input_is_rejected_with_a_clear_message(model, points, keypoints, message):
  with pytest.raises(ValueError, match=message):
    spinnet_jax.describe(points, keypoints, model=model)


def test_no_keypoints_gives_an_empty_result(model, cloud):
  out = spinnet_jax.describe(cloud, np.zeros((0, 3)), model=model)
  assert out.shape == (0, 32)


def test_millimetre_cloud_is_diagnosed(model, cloud):
  with pytest.raises(ValueError, match="millimetres"):
    spinnet_jax.describe(cloud * 1000, cloud[:3] * 1000, model=model)


def test_keypoints_far_from_the_cloud(model, cloud, caplog):
  with caplog.at_level(logging.WARNING):
    out = spinnet_jax.describe(cloud, cloud[:2] + 100.0, model=model)
  assert "2 of 2 keypoints have no neighbour" in caplog.text and np.isfinite(out).all()
  caplog.clear()
  with caplog.at_level(logging.WARNING):
    out = spinnet_jax.describe(cloud, np.concatenate([cloud[:2], cloud[:1] + 100.0]), model=model)
  assert "have no neighbour" in caplog.text
  assert np.isfinite(out).all()


def test_a_lonely_keypoint_has_one_outcome_alone_mixed_and_in_any_chunk(model, cloud, caplog,
                                                                         monkeypatch):
  # The rule (input_checks.check_scale): a keypoint without a neighbour gets a warning and the
  # descriptor of a patch holding only itself, whatever the other keypoints of the call.
  far = cloud[:1] + 100.0
  ordinary = cloud[:8]
  chunks = {"alone": far, "mixed": np.concatenate([ordinary[:3], far, ordinary[3:6]]),
            "chunk 1": np.concatenate([far, ordinary[:3]]),
            "chunk 3": np.concatenate([ordinary[6:8], far])}
  lonely_row = {"alone": 0, "mixed": 3, "chunk 1": 0, "chunk 3": 2}
  descriptors = {}
  for name, keypoints in chunks.items():
    caplog.clear()
    with caplog.at_level(logging.WARNING):
      out = spinnet_jax.describe(cloud, keypoints, model=model)
    assert "1 of" in caplog.text and "have no neighbour" in caplog.text, name
    assert np.isfinite(out).all(), name
    descriptors[name] = out[lonely_row[name]]
  for name, descriptor in descriptors.items():
    np.testing.assert_allclose(descriptor, descriptors["alone"], atol=1e-6, err_msg=name)
  # The same list as one call of three search and network chunks, and through the traced path.
  monkeypatch.setattr(batching, "_SEARCH_CHUNK", 4)
  full = np.concatenate([far, ordinary[:7], far])  # rows 0 and 8: the first and third chunks
  whole = spinnet_jax.describe(cloud, full, model=model, batch_size=3)
  np.testing.assert_allclose(whole[[0, 8]], np.stack([descriptors["alone"]] * 2), atol=1e-6)
  traced = jax.jit(spinnet_jax.make_describe_fn(model))(
      jnp.asarray(cloud, jnp.float32), jnp.asarray(far, jnp.float32), jax.random.key(0))
  np.testing.assert_allclose(np.asarray(traced)[0], descriptors["alone"], atol=1e-5)


@pytest.mark.parametrize("kind", ["flat", "line", "single"])
def test_degenerate_neighbourhoods_give_finite_descriptors(model, kind):
  rng = np.random.default_rng(4)
  if kind == "flat":
    cloud = np.c_[rng.uniform(-0.3, 0.3, (800, 2)), np.full(800, 2.0)]
  elif kind == "line":
    cloud = np.c_[rng.uniform(-0.3, 0.3, 800), np.zeros(800), np.full(800, 2.0)]
  else:
    cloud = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
  cloud = np.concatenate([cloud, cloud + [3.0, 0, 0]])  # a span that is clearly metres
  out = spinnet_jax.describe(cloud, cloud[:2], model=model)
  assert np.isfinite(out).all()
  np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)


def test_describe_patches_validation(model):
  with pytest.raises(ValueError, match="\\(B, n, 3\\)"):
    spinnet_jax.describe_patches(np.zeros((4, 3)), model=model)
  with pytest.raises(ValueError, match="NaN"):
    spinnet_jax.describe_patches(np.full((1, 8, 3), np.nan), model=model)
  assert spinnet_jax.describe_patches(np.zeros((0, 8, 3)), model=model).shape == (0, 32)


def test_cylindrical_volume_shape():
  patches = np.random.default_rng(0).normal(size=(2, 64, 3)).astype(np.float32) * 0.1
  volume = spinnet_jax.cylindrical_volume(patches, "kitti")
  assert volume.shape == (2, 9, 30, 60, 30, 3)


@pytest.mark.slow
def test_real_fragment_describe_and_jit(weights_home, shared_dir):
  """The released weights on a real 3DMatch fragment through the public API."""
  from spinnet_jax import io  # pylint: disable=g-import-not-at-top
  fragment = shared_dir / "data/3dmatch/fragments_2p5cm/7-scenes-redkitchen/cloud_bin_0.npz"
  cloud = io.read_point_cloud(fragment)
  keypoints = cloud[::997][:10]
  out = spinnet_jax.describe(cloud, keypoints, model="3dmatch")
  assert out.shape == (10, 32) and np.isfinite(out).all()
  # The user's own jit around describe (the pure float32 path), same seed: the same patches.
  jitted = jax.jit(lambda p, k: spinnet_jax.describe(p, k))(
      jnp.asarray(cloud, jnp.float32), jnp.asarray(keypoints, jnp.float32))
  np.testing.assert_allclose(np.asarray(jitted), out, atol=1e-4)
  assert np.min(np.sum(np.asarray(jitted) * out, axis=1)) > 0.9999


def test_every_chunk_is_checked_for_neighbours(model, cloud, monkeypatch, caplog):
  monkeypatch.setattr(batching, "_SEARCH_CHUNK", 4)  # three search chunks below
  far = cloud[:8] + 100.0
  with caplog.at_level(logging.WARNING):
    out = spinnet_jax.describe(cloud, np.concatenate([far, cloud[:2]]), model=model)
  assert "8 of 10 keypoints have no neighbour" in caplog.text and np.isfinite(out).all()
  caplog.clear()
  with caplog.at_level(logging.WARNING):
    out = spinnet_jax.describe(cloud, np.concatenate([far, far[:2]]), model=model)
  assert "10 of 10 keypoints have no neighbour" in caplog.text and np.isfinite(out).all()


def test_small_api_edges(model, cloud):
  with pytest.raises(ValueError, match="batch_size must be a positive integer"):
    spinnet_jax.describe(cloud, cloud[:2], model=model, batch_size=0)
  with pytest.raises(ValueError, match="batch_size"):
    spinnet_jax.describe_patches(np.zeros((2, 8, 3)), model=model, batch_size=0)
  assert spinnet_jax.describe(cloud, [], model=model).shape == (0, 32)
  with pytest.raises(ValueError, match="Did you mean '3dmatch'"):
    spinnet_jax.get_preset("3dmatc")
  with pytest.raises(FileNotFoundError, match="Did you mean 'kitti'"):
    spinnet_jax.load_pretrained("KITTI")


def _room(rng: np.random.Generator, num: int = 4000) -> np.ndarray:
  """Points on the walls, floor and ceiling of a 5 x 5 x 3 m room (metres)."""
  low, high = np.array([-2.5, -2.5, 0.0]), np.array([2.5, 2.5, 3.0])
  points = rng.uniform(low, high, (num, 3))
  axis, side = rng.integers(0, 3, num), rng.integers(0, 2, num)
  points[np.arange(num), axis] = np.where(side, high[axis], low[axis])
  return points


def test_unit_hints_name_the_likely_unit(model, caplog):
  room = _room(np.random.default_rng(8))
  with pytest.raises(ValueError, match="centimetres: divide the coordinates by 100"):
    spinnet_jax.describe(room * 100, room[:3] * 100, model=model)
  with pytest.raises(ValueError, match="millimetres: divide the coordinates by 1000") as error:
    spinnet_jax.describe(room * 1000, room[:3] * 1000, model=model)
  assert "--scale 0.001" in str(error.value)  # what the command-line user types
  with caplog.at_level(logging.WARNING):
    out = spinnet_jax.describe(room / 1000, room[:3] / 1000, model=model)
  assert "under two support radii" in caplog.text and "kilometres" in caplog.text
  assert np.isfinite(out).all()


def test_float16_input_is_warned_about(model, cloud, caplog):
  with caplog.at_level(logging.WARNING):
    spinnet_jax.describe(cloud.astype(np.float16), cloud[:2], model=model)
  assert "float16" in caplog.text


@pytest.mark.parametrize("where", ["origin", "far", "first row"])
def test_padding_rows_never_count_as_neighbours(where):
  """Padding is marked by a count (`descriptor.padding`): a keypoint at the old zero fill, at the
  old far value, or on the first row that the padding now repeats counts only the real points."""
  from spinnet_jax.descriptor import patches  # pylint: disable=g-import-not-at-top
  points = np.random.default_rng(1).uniform(5.0, 6.0, (40, 3)).astype(np.float32)  # 24 pad rows
  keypoint = {"origin": np.zeros((1, 3)), "far": np.full((1, 3), 1e30),
              "first row": points[:1]}[where].astype(np.float32)
  indices, counts = patches.neighbour_indices(points, keypoint, PRESET)
  # In float64: the far keypoint's squared distance (3e60) overflows float32.
  inside = np.sum(np.sum((points.astype(np.float64) - keypoint) ** 2, axis=1)
                  < PRESET.support_radius ** 2)
  assert int(counts[0]) == inside and (where == "first row") == (inside > 0)
  rows = np.asarray(indices)[0]
  assert (rows < 40).all() and set(rows[rows >= 0]) <= set(range(40))
  scanned, num = patches.pad_cloud(jnp.asarray(points), 64)
  assert scanned.shape == (64, 3) and int(num) == 40


def _nearest_patches(cloud: np.ndarray, num: int, size: int) -> np.ndarray:
  """(num, size, 3) patches of the cloud's nearest points, the keypoint as the last row."""
  patches = []
  for keypoint in cloud[:num]:
    nearest = np.argsort(np.linalg.norm(cloud - keypoint, axis=1))[1:size]
    patches.append(np.concatenate([cloud[nearest], keypoint[None]]))
  return np.stack(patches)


def _bf16_products(text: str) -> list[str]:
  products = re.findall(r"stablehlo\.(?:convolution|dot_general)[^\n]*", text)
  return [p for p in products if "bf16" in p]


def test_bfloat16_reaches_the_network_with_a_program_of_its_own(model, cloud):
  patches = _nearest_patches(cloud, 4, PRESET.points_per_patch)
  full = spinnet_jax.describe_patches(patches, model=model)
  half = spinnet_jax.describe_patches(patches, model=model, precision="bfloat16")
  assert np.sum(full * half, axis=1).min() > 0.99 and not np.array_equal(full, half)
  program = programs.network_program(model.graphdef, PRESET, "bfloat16")
  assert program is not programs.network_program(model.graphdef, PRESET)
  assert program.options == compilation.compiler_options(precision="bfloat16")
  # describe's four patches have the same shapes: the bfloat16 program compiled once serves both.
  described = spinnet_jax.describe(cloud, cloud[:4], model=model, precision="bfloat16")
  assert program.traces == 1 and np.isfinite(described).all()
  # The compiled programs (cached by the calls above, so no new compilation): XLA:CPU may carry
  # out bfloat16 products in float32, but the rounding of their inputs to bfloat16 stays.
  args = (model.params, np.zeros((4, PRESET.points_per_patch, 3), np.float32),
          np.ones((4, 3), np.float32))
  assert "bf16" in program.compile(*args).as_text()


def test_float32_stays_the_default(model, cloud):
  np.testing.assert_array_equal(spinnet_jax.describe(cloud, cloud[:3], model=model),
                                spinnet_jax.describe(cloud, cloud[:3], model=model,
                                                     precision="float32"))
  assert spinnet_jax.make_describe_fn(model).precision == "float32"


def test_make_describe_fn_traces_the_precision_it_is_given(model, cloud):
  points = jnp.asarray(cloud[:400], jnp.float32)
  key = jax.random.key(0)
  half = spinnet_jax.make_describe_fn(model, precision="bfloat16", batch_size=2)
  full = spinnet_jax.make_describe_fn(model, batch_size=2)
  # The module's name (the function's) aside, the lowered programs are compared whole.
  lower = lambda fn: re.sub(r"module @\S+", "module", jax.jit(fn).lower(
      points, points[:2], key).as_text())
  assert _bf16_products(lower(half))
  assert _bf16_products(lower(lambda p, k, r: half.apply(half.params, p, k, r)))
  override = lower(lambda p, k, r: half(p, k, r, precision="float32"))
  assert override == lower(full) != lower(half), "a call's precision overrides the function's"


@pytest.mark.parametrize("call", [
    lambda m, c: spinnet_jax.describe(c, c[:2], model=m, precision="float16"),
    lambda m, c: spinnet_jax.describe_patches(c[None, :8], model=m, precision="bf16"),
    lambda m, c: spinnet_jax.make_describe_fn(m, precision="half"),
    lambda m, c: spinnet_jax.make_describe_fn(m)(jnp.asarray(c, jnp.float32), c[:2],
                                                 jax.random.key(0), precision="float64"),
    lambda m, c: jax.jit(lambda p, k: spinnet_jax.describe(p, k, model=m, precision="fp32"))(
        jnp.asarray(c, jnp.float32), c[:2]),
], ids=["describe", "describe_patches", "make_describe_fn", "DescribeFn", "traced"])
def test_unknown_precision_is_a_clear_error_at_every_entry(model, cloud, call):
  with pytest.raises(ValueError, match=r"precision must be one of \('float32', 'bfloat16'\)"):
    call(model, cloud)
