"""The formulations each backend and precision runs: pruning under vmap, dense query, precision.

The pruned voxel query must stay pruned when batched with `jax.vmap` (one switch branch for the
batch, not a select over all of them), the dense query used on GPUs must give the same hits, the
float32 program must ask for full float32 products (GPUs default to TF32), and the bfloat16 mode
must be a close, opt-in approximation.
"""

from __future__ import annotations

import re

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from helpers import random_model, small_preset, surface_cloud
from spinnet_jax.descriptor import ball_query
from spinnet_jax.descriptor import initialisation
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import spatial_transformer as st
from spinnet_jax.descriptor import voxel_query
from spinnet_jax.descriptor.presets import get_preset


def _aligned_patches(preset, num, seed=0):
  rng = np.random.default_rng(seed)
  patches = [np.concatenate([surface_cloud(rng, preset.points_per_patch - 1,
                                           0.9 * preset.support_radius, centre=(0.0, 0.0, 0.0)),
                             np.zeros((1, 3))]) for _ in range(num)]
  return jnp.asarray(np.stack(patches), jnp.float32)


def _primitives(jaxpr) -> set[str]:
  names = set()
  for eqn in jaxpr.eqns:
    names.add(eqn.primitive.name)
    for sub in jax.extend.core.jaxprs_in_params(eqn.params):
      names |= _primitives(sub)
  return names


def test_pruned_query_keeps_its_switch_under_vmap():
  preset = small_preset()
  aligned = _aligned_patches(preset, 3)
  batched = jax.vmap(lambda a: voxel_query.voxel_query_pruned(a, preset))
  # A batched lax.switch would become select_n over every branch; ours stays a conditional.
  assert "cond" in _primitives(jax.make_jaxpr(batched)(aligned).jaxpr)
  indices, counts = jax.jit(batched)(aligned)
  for i in range(aligned.shape[0]):
    one_indices, one_counts = jax.jit(lambda a: voxel_query.voxel_query_pruned(a, preset))(
        aligned[i])
    np.testing.assert_array_equal(counts[i], one_counts)
    np.testing.assert_array_equal(indices[i], one_indices)


def test_pruned_query_survives_nested_vmap():
  preset = small_preset()
  aligned = _aligned_patches(preset, 4).reshape(2, 2, preset.points_per_patch, 3)
  nested = jax.jit(jax.vmap(jax.vmap(lambda a: voxel_query.voxel_query_pruned(a, preset))))
  _, counts = nested(aligned)
  flat = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query_pruned(a, preset)))
  np.testing.assert_array_equal(counts.reshape(4, -1), flat(aligned.reshape(4, -1, 3))[1])


@pytest.mark.slow
def test_dense_query_equals_pruned_on_golden_patches(golden):
  g = golden("3dmatch")
  preset = get_preset("3dmatch")
  aligned = jnp.asarray(g["aligned_points"][:2])
  dense = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query_dense(a, preset)))(aligned)
  pruned = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query_pruned(a, preset)))(aligned)
  np.testing.assert_array_equal(dense[1], g["voxel_hit_count"][:2].astype(np.int32))
  np.testing.assert_array_equal(dense[1], pruned[1])
  np.testing.assert_array_equal(dense[0], pruned[0])


@pytest.mark.parametrize("num_words",
                         [1, 3, ball_query.GATHER_WORDS - 1, ball_query.GATHER_WORDS, 20, 64])
def test_first_hits_few_words_both_formulations_match_a_reference(num_words):
  # Rows of fewer than _GATHER_WORDS words take the select scan, longer ones the count-and-gather
  # form; both must give the first k set bits in index order, in either layout.
  rng = np.random.default_rng(num_words)
  density = rng.uniform(0.0, 0.6, size=(200, 1))
  bits = rng.random((200, num_words * 32)) < density
  bits[:5] = False  # empty rows
  words = np.zeros((200, num_words), np.uint32)
  for b in range(32):
    words |= bits[:, b::32].astype(np.uint32) << np.uint32(b)
  k = 30
  hits, counts = jax.jit(lambda w: ball_query.first_hits_few_words(w, k))(jnp.asarray(words))
  hits_t, counts_t = jax.jit(lambda w: ball_query.first_hits_few_words(w, k, slot_major=True))(
      jnp.asarray(words))
  np.testing.assert_array_equal(np.asarray(hits_t).T, hits)
  np.testing.assert_array_equal(counts_t, counts)
  order = np.arange(bits.shape[1])
  for row in range(200):
    expected = order[bits[row]]
    assert counts[row] == len(expected)
    used = min(k, len(expected))
    np.testing.assert_array_equal(np.asarray(hits[row, :used]), expected[:used])


def test_voxel_lookup_int16_indices_equal_the_int32_query():
  preset = small_preset()
  aligned = _aligned_patches(preset, 2)
  keypoints = jnp.ones((2, 3), jnp.float32)
  _, indices, counts = jax.jit(lambda o, k: st.voxel_lookup(o, k, preset))(aligned, keypoints)
  assert indices.dtype == jnp.int16
  aligned_again = jax.vmap(lambda o, k: st.aligned_patch(o, k, preset.use_reference_axis))(
      aligned, keypoints)
  wide = jax.jit(jax.vmap(lambda a: voxel_query.voxel_query(a, preset)))(aligned_again)
  assert wide[0].dtype == jnp.int32
  np.testing.assert_array_equal(indices, wide[0])
  np.testing.assert_array_equal(counts, wide[1])


def _lowered_text(model, precision):
  graphdef, state = nnx.split(model.network)
  preset = model.preset
  offsets = jnp.zeros((2, preset.points_per_patch, 3), jnp.float32)
  keypoints = jnp.ones((2, 3), jnp.float32)

  def run(state, offsets, keypoints):
    coordinates = st.voxel_coordinates(offsets, keypoints, preset)
    return nnx.merge(graphdef, state).from_coordinates(*coordinates, precision=precision)

  return jax.jit(run).lower(state, offsets, keypoints).as_text()


def test_float32_program_asks_for_highest_precision_everywhere():
  text = _lowered_text(random_model(small_preset()), "float32")
  products = re.findall(r"stablehlo\.(?:convolution|dot_general)[^\n]*", text)
  assert len(products) >= 12, "expected the 11 convolutions and the alignment products"
  loose = [p for p in products if "HIGHEST" not in p]
  assert not loose, f"products without precision HIGHEST: {loose[:3]}"


def test_bfloat16_program_convolves_bfloat16_inputs():
  text = _lowered_text(random_model(small_preset()), "bfloat16")
  convolutions = re.findall(r"stablehlo\.convolution[^\n]*", text)
  assert len(convolutions) == 11
  assert all("bf16" in c for c in convolutions)


def test_bfloat16_descriptors_are_close_to_float32():
  preset = small_preset()
  model = random_model(preset)
  aligned = _aligned_patches(preset, 2, seed=3)
  volume = jax.vmap(lambda a: st.spun_voxels(a, preset).reshape(preset.volume_shape))(aligned)
  full = np.asarray(model.network(volume))
  half = np.asarray(model.network(volume, precision="bfloat16"))
  cosine = np.sum(full * half, 1) / np.linalg.norm(full, axis=1) / np.linalg.norm(half, axis=1)
  assert cosine.min() > 0.99
  assert not np.array_equal(full, half), "bfloat16 mode changed nothing"


def test_unknown_precision_is_refused():
  model = random_model(small_preset())
  with pytest.raises(ValueError, match="precision must be one of"):
    model.network(jnp.zeros((1,) + model.preset.volume_shape), precision="float16")


def _ynn_fused_bodies(hlo: str) -> list[str]:
  """The bodies of the computations XLA:CPU handed to YNNPACK fusions in an optimised module."""
  names = re.findall(r"calls=%([\w.\-]+)[^\n]*__ynn_fusion", hlo)
  bodies = []
  for name in names:
    match = re.search(rf"^%{re.escape(name)} [^\n]*\{{\n(.*?)^\}}", hlo, re.S | re.M)
    assert match, f"fused computation {name} not found in the module"
    bodies.append(match.group(1))
  return bodies


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="YNNPACK fusions are XLA:CPU's")
def test_network_convolutions_stay_out_of_ynnpack_under_default_options():
  # A user's own jax.jit compiles our network with XLA's default options, where YNNPACK fusions
  # are on and ran these convolutions 3-5x slower than XLA's own (network.py `_convolve`).
  network = initialisation.random_spinnet(0)
  network.eval()
  graphdef, state = nnx.split(network)
  planes = [jax.ShapeDtypeStruct((1, 9, 40, 80, 30), jnp.float32)] * 3
  hlo = jax.jit(lambda s, x, y, z: nnx.merge(graphdef, s).from_coordinates(x, y, z)).lower(
      state, *planes).compile().as_text()
  assert len(re.findall(r"\bconvolution\(", hlo)) == 11, "expected the 11 convolutions"
  fused = [body for body in _ynn_fused_bodies(hlo) if re.search(r"\bconvolution\(", body)]
  assert not fused, f"{len(fused)} convolutions were handed to YNNPACK"
