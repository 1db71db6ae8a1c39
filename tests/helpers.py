"""Test helpers shared across the suite: synthetic patches, random models, equivariance checks."""

from __future__ import annotations

import importlib.util
import pathlib
import pickle
import types

import chex
import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.descriptor import initialisation
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor.presets import Preset, get_preset

# The repository's root, for test files in any folder under tests/ (helpers.py stays in tests/).
REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def load_file(path: pathlib.Path, name: str | None = None) -> types.ModuleType:
  """A Python file outside the package (a config, a benchmark script) as a module, as train.py
  loads its configs."""
  spec = importlib.util.spec_from_file_location(name or pathlib.Path(path).stem, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def small_preset(base: str = "3dmatch", **changes) -> Preset:
  """A published preset with a smaller grid and patch, for fast tests (same radii)."""
  defaults = dict(name=f"{base}_small", elevation_rings=10, points_per_patch=512)
  defaults.update(changes)
  return get_preset(base).replace(**defaults)


def random_model(preset: Preset, seed: int = 0) -> model_lib.SpinNetModel:
  network = initialisation.random_spinnet(seed)
  # Fresh BatchNorm statistics (variance 1) leave a random network nearly blind to centimetre
  # offsets; the released weights scale them up ~45x in the point layer. Do the same here so that
  # the tests' random networks are sensitive to their input.
  network.point_norm.var[...] = jnp.full_like(network.point_norm.var[...], 5e-4)
  network.eval()
  return model_lib.SpinNetModel(network, preset, f"random init {seed}")


def surface_cloud(rng: np.random.Generator, num: int, radius: float,
                  centre=(0.2, -0.1, 2.0)) -> np.ndarray:
  """Points on a curved, bumpy surface patch facing the sensor at the origin (like a depth scan)."""
  uv = rng.uniform(-radius, radius, size=(num, 2))
  height = 0.15 * radius * np.sin(3 * uv[:, 0] / radius) * np.cos(2 * uv[:, 1] / radius)
  height += 0.2 * (uv[:, 0] ** 2 + 0.5 * uv[:, 1] ** 2) / radius
  points = np.stack([uv[:, 0], uv[:, 1], height], axis=1)
  return (points + np.asarray(centre)).astype(np.float64)


def rotation_z(angle: float) -> np.ndarray:
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quarter_turns_z(points: np.ndarray, turns: int) -> np.ndarray:
  """Rotates about +Z by turns * 90 degrees exactly (coordinate swaps, no rounding)."""
  x, y, z = points[..., 0], points[..., 1], points[..., 2]
  for _ in range(turns % 4):
    x, y = -y, x
  return np.stack([x, y, z], axis=-1)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] = -q[:, 0]
  return q


def assert_azimuth_equivariant(volume_fn, points: np.ndarray, sectors: int, m: int,
                               rotate, *, atol: float = 1e-5, min_equal_fraction: float = 1.0):
  """Checks volume_fn(rotate(points)) == roll(volume_fn(points), m) along the azimuth axis.

  Args:
    volume_fn: maps (n, 3) aligned points to a (J, K, L, ...) array.
    points: (n, 3) aligned points.
    sectors: L.
    m: number of sectors the rotation should roll by.
    rotate: the rotation applied to the points (by 2 pi m / L about +Z).
    atol: tolerance on the volume entries.
    min_equal_fraction: the share of voxels that must match (rounding of a non-exact rotation can
      move a point across a voxel-ball boundary).
  """
  base = np.asarray(volume_fn(jnp.asarray(points, jnp.float32)))
  turned = np.asarray(volume_fn(jnp.asarray(rotate(points), jnp.float32)))
  chex.assert_equal_shape([base, turned])
  assert base.shape[2] == sectors
  expected = np.roll(base, m, axis=2)
  voxel_close = np.all(np.abs(turned - expected) <= atol, axis=tuple(range(3, base.ndim)))
  fraction = voxel_close.mean()
  assert fraction >= min_equal_fraction, (
      f"only {fraction:.5f} of voxels match the roll by {m} sectors (needed "
      f"{min_equal_fraction}); first mismatch at {np.argwhere(~voxel_close)[:1].tolist()}")
  # A roll by m must not look like any other roll.
  if m % sectors:
    assert not np.allclose(turned, base, atol=atol) or np.allclose(base, np.roll(base, 1, 2))


def descriptors(model: model_lib.SpinNetModel, offsets, keypoints) -> np.ndarray:
  return np.asarray(model.describe_offsets(jnp.asarray(offsets, jnp.float32),
                                           jnp.asarray(keypoints, jnp.float32)))



def legacy_torch_save(path, array) -> None:
  """What torch.save(array, path, _use_new_zipfile_serialization=False) writes for a numpy array
  (Predator's and GeoTransformer's .pth fragments)."""
  with open(path, "wb") as f:
    pickle.dump(0x1950a86a20f9469cfc6c, f, protocol=2)
    pickle.dump(1001, f, protocol=2)
    pickle.dump({"protocol_version": 1001, "little_endian": True}, f, protocol=2)
    pickle.dump(array, f, protocol=2)
    pickle.dump([], f, protocol=2)
