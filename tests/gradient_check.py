"""Finite-difference checks of descriptor gradients, shared by tests/test_gradients.py and
benchmarks/gradient_check.py.

The descriptor is piecewise smooth: the patch's rows and every voxel's hits are integers (read
under stop_gradient), and the network's ReLUs and max-pools switch branch as points move, so the
gradient is that of the smooth piece the input lies on. Finite differences are compared along
segments inside one piece: the integer structure is the same at both ends and the middle, and
the directional derivative (forward mode) agrees there to 1%. The pipeline runs in float32,
whose rounding leaves ~1e-5 of noise in the scalar; the slope is fitted over 21 samples of a
+-2e-4 m segment and compared where it stands out of that noise (|slope| >= 3). Points
coinciding with the keypoint are left out: there a voxel's max-pool has a tie between the point
and the keypoint's own row, a kink at the input itself. See docs/functional.md.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import spinnet_jax
from spinnet_jax import patches as patches_lib
from spinnet_jax import spatial_transformer

STEPS = np.linspace(-1.0, 1.0, 21)


@dataclasses.dataclass
class Search:
  errors: list  # relative errors |fd - analytic| / |analytic| of the smooth segments found
  tried: int
  weak: int  # directional derivative below the float32 noise floor
  crossings: int  # the segment crosses a ball or voxel boundary
  kinks: int  # a ReLU or max-pool switches inside the segment


class PointGradientCheck:
  """The scalar w . describe(points, keypoint) of a real 3DMatch patch, and its pieces."""

  def __init__(self, patch: np.ndarray, model="3dmatch"):
    self.cloud = np.unique(patch, axis=0).astype(np.float32)
    self.keypoint = patch[-1:].astype(np.float32)
    model = spinnet_jax.load_pretrained(model)
    fn = spinnet_jax.make_describe_fn(model, normalize=False)
    self.params = fn.params
    key = jax.random.key(0)
    weights = np.asarray(jax.random.normal(jax.random.key(1), (1, 32)))
    keypoint, preset = self.keypoint, model.preset

    def scalar(params, points):
      return jnp.sum(fn.apply(params, points, keypoint, key) * weights)

    def structure(points):
      """Everything integer the descriptor depends on: patch rows, voxel hits and counts."""
      rows, _ = patches_lib.neighbour_indices(points, keypoint, preset, key=key)
      offsets, _ = patches_lib.extract_patches(points, keypoint, preset, key=key)
      _, hits, counts = spatial_transformer.voxel_lookup(offsets, keypoint, preset)
      return rows, hits, counts

    def slope_along(points, direction):
      return jax.jvp(lambda p: scalar(self.params, p), (points,), (direction,))[1]

    self.scalar = scalar
    self.values = jax.jit(jax.vmap(lambda p: scalar(self.params, p)))
    self.structures = jax.jit(jax.vmap(structure))
    self.slopes = jax.jit(jax.vmap(slope_along, in_axes=(0, None)))
    self.grad = np.asarray(jax.jit(jax.grad(scalar, argnums=1))(self.params, self.cloud))

  def search(self, wanted: int, max_tries: int, seed: int = 0, eps: float = 2e-4,
             min_slope: float = 3.0) -> Search:
    """Relative errors of finite differences along random one-point directions."""
    cloud, grad = self.cloud, self.grad
    rng = np.random.default_rng(seed)
    # Directions moving one point among those the scalar depends on most (elsewhere the
    # derivative is below what float32 finite differences resolve).
    at_keypoint = (cloud == self.keypoint).all(axis=1)
    strong = [i for i in np.argsort(-np.linalg.norm(grad, axis=1)) if not at_keypoint[i]][:128]
    found = Search([], 0, 0, 0, 0)
    while len(found.errors) < wanted and found.tried < max_tries:
      found.tried += 1
      direction = np.zeros_like(cloud)
      direction[rng.choice(strong)] = rng.normal(size=3)
      direction /= np.linalg.norm(direction)
      analytic = float(np.sum(grad * direction))
      if abs(analytic) < min_slope:
        found.weak += 1
        continue
      clouds = cloud[None] + (eps * STEPS.astype(np.float32))[:, None, None] * direction[None]
      probe = clouds[[0, len(STEPS) // 2, -1]]
      structures = jax.tree.map(np.asarray, self.structures(probe))
      if not all((s == s[:1]).all() for s in structures):
        found.crossings += 1
        continue
      ends = np.asarray(self.slopes(probe, direction))
      assert abs(ends[1] - analytic) < 1e-4 * abs(analytic), "forward and reverse mode differ"
      if np.abs(ends - ends[1]).max() > 1e-2 * abs(analytic):
        found.kinks += 1
        continue
      values = np.asarray(self.values(clouds), np.float64)
      slope = float(np.polyfit(eps * STEPS, values, 1)[0])
      found.errors.append(abs(slope - analytic) / abs(analytic))
    return found
