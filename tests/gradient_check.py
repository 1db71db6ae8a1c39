"""Finite-difference checks of descriptor gradients, shared by tests/descriptor/test_gradients.py
and benchmarks/descriptor/gradient_check.py.

With respect to one point, the descriptor is piecewise linear: the patch's rows and every voxel's
hits are integers (read under stop_gradient), so it jumps where a point crosses a voxel ball's or
the support ball's surface (a boundary); between boundaries the network (ReLU, max-pool, convs
and inference batch norm) is piecewise linear, with kinks where a ReLU or max-pool switches, and
only the reference axis (which a point moves a little) is curved. Kinks are dense, about one per
1e-4 m along a random one-point direction, and float32 leaves ~1e-6 (KITTI) to ~1e-5 (3DMatch:
its reference axis comes from a float32 eigh) of rounding noise in a unit projection of the
descriptor, so the check picks its segments rather than searching for them:

1. A direction moves one of the points with the largest gradient along a random unit vector u,
   over +-eps. eps is at most a third of the point's distance to its nearest voxel-ball or
   support-ball surface (in the aligned frame the voxel query sees), so the point crosses none.
   Moving it also turns the reference axis, which moves every other point (~1e-4 of eps); eps is
   cut so they move under 1e-7 m, and a direction that would carry one of them across a surface
   (float64 replay of the alignment) is left out.
2. The scalar is w . descriptor with w the unit vector of the descriptor's derivative along
   the direction (the projection that changes most; any fixed w is a valid
   test function). A direction is compared when eps * derivative >= `min_change`, enough for
   the noise to move the fitted slope by < 0.3 %.
3. At K points of the segment the integer structure (patch rows, voxel hits and counts) is
   checked equal, and the forward-mode derivative of the scalar equal to 0.2 %: then the segment
   has no boundary and no kink that matters, the scalar is linear along it, and its
   least-squares slope over the K samples is the finite difference.
4. The finite difference is compared with `jax.grad` of the scalar at the segment's centre,
   dotted with the direction.

Points coinciding with the keypoint are left out: there a voxel's max-pool has a tie between
the point and the keypoint's own row, a kink at the input itself. See docs/functional.md.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import spinnet_jax
from spinnet_jax.descriptor import patches as patches_lib
from spinnet_jax.descriptor import spatial_transformer
from spinnet_jax.descriptor import voxel_query

# The released weights on a coarser cylindrical grid, for CI: the network's convolutions read any
# grid of 9 shells and at least 9 rings (presets.py), so every piece the gradient runs through is
# the released model's (the ball queries, the reference axis where the preset has one, the
# published empty-voxel rule, every layer with its released weights) on 12 x 16 voxels of 8
# points and 512 points a patch instead of 40 x 80 (30 x 60 for KITTI) of 30 and 2,048: the KITTI
# test's search took 51 s instead of 514 s, its file 89 s instead of 656 s, at load average 5-8
# (benchmarks/descriptor/gradient_check.py runs the full grid).
COARSE = {"elevation_rings": 12, "azimuth_sectors": 16, "points_per_voxel": 8,
          "points_per_patch": 512}
STEPS = np.linspace(-1.0, 1.0, 21)  # finite differences w.r.t. the weights (test_gradients.py)
_OTHERS_MOVE = 1e-7  # m: how far the turning reference axis may move the other points
_NEAR = 1e-6  # m: surfaces nearer than this to a point are replayed per direction


@dataclasses.dataclass
class Segment:
  point: int  # the cloud row moved
  eps: float  # half-length (m)
  margin: float  # the point's distance to its nearest ball surface (m)
  numeric: float  # least-squares slope of the scalar's K samples
  analytic: float  # jax.grad of the scalar at the centre, along the direction
  forward: float  # the forward-mode derivative at the centre, along the direction
  reverse: float  # jax.grad at the centre, along the direction (not the rounded path)

  @property
  def error(self) -> float:
    return abs(self.numeric - self.analytic) / abs(self.analytic)


@dataclasses.dataclass
class Search:
  segments: list  # the compared segments
  tried: int = 0  # directions drawn
  frame: int = 0  # the turning reference axis would carry another point across a surface
  weak: int = 0  # eps * derivative below `min_change`
  crossings: int = 0  # the integer structure changed along the segment all the same
  kinks: int = 0  # the derivative changed along the segment by more than `max_kink`

  @property
  def errors(self) -> np.ndarray:
    return np.asarray([s.error for s in self.segments])


def _aligned64(offsets: np.ndarray, keypoint: np.ndarray) -> np.ndarray:
  """The alignment of `spatial_transformer.aligned_patch`, replayed in float64 (no degenerate
  axis here): scatter matrix, smallest eigenvector towards the sensor, Rodrigues rotation."""
  _, vectors = np.linalg.eigh(offsets.T @ offsets)
  axis = vectors[:, 0] if vectors[:, 0] @ keypoint <= 0 else -vectors[:, 0]
  cross = np.cross(axis, [0.0, 0.0, 1.0])
  c = cross / np.linalg.norm(cross)
  theta = np.arccos(np.clip(axis[2], -1.0, 1.0))
  k = np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])
  rotation = np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * k @ k
  return offsets @ rotation.T


def _unit(v: np.ndarray) -> np.ndarray:
  return v / np.linalg.norm(v)


def _in_chunks(fn, size: int, *arrays):
  """fn over the leading axis in chunks of exactly `size` (the last padded), so each jitted
  function compiles once, whatever the number of samples; numpy results."""
  total = len(arrays[0])
  outs = []
  for start in range(0, total, size):
    chunk = [np.asarray(a[start:start + size]) for a in arrays]
    pad = size - len(chunk[0])
    if pad:
      chunk = [np.concatenate([c, np.repeat(c[-1:], pad, 0)]) for c in chunk]
    outs.append(jax.tree.map(lambda x: np.asarray(x)[:size - pad], fn(*chunk)))
  return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


class PointGradientCheck:
  """The descriptor of a real 3DMatch patch as a function of its points, and its pieces.

  `geometry` replaces fields of the model's preset (`COARSE`: the grid CI checks on); the
  weights stay the released ones.
  """

  def __init__(self, patch: np.ndarray, model="3dmatch", weight_grad: bool = False,
               geometry: dict | None = None):
    self.cloud = np.unique(patch, axis=0).astype(np.float32)
    self.keypoint = patch[-1:].astype(np.float32)
    preset = None
    if geometry:
      preset = spinnet_jax.get_preset(model).replace(**geometry)
    model = spinnet_jax.load_pretrained(model, preset=preset)
    fn = spinnet_jax.make_describe_fn(model, normalize=False)
    self.params = fn.params
    self.preset = preset = model.preset
    self.key = key = jax.random.key(0)
    weights = np.asarray(jax.random.normal(jax.random.key(1), (1, 32)))
    keypoint = self.keypoint

    def describe(params, points):
      return fn.apply(params, points, keypoint, key)[0]

    def scalar(params, points):
      """A fixed random projection of the descriptor (the weight-gradient test's scalar)."""
      return jnp.sum(describe(params, points) * weights)

    def structure(points):
      """Everything integer the descriptor depends on: patch rows, voxel hits and counts."""
      rows, _ = patches_lib.neighbour_indices(points, keypoint, preset, key=key)
      offsets, _ = patches_lib.extract_patches(points, keypoint, preset, key=key)
      _, hits, counts = spatial_transformer.voxel_lookup(offsets, keypoint, preset)
      return rows, hits, counts

    # The weights go in as arguments: closed over, XLA would constant-fold them for minutes.
    def forward(params, points, tangent):
      return jax.jvp(lambda p: describe(params, p), (points,), (tangent,))

    def projected_grad(params, points, w):
      return jax.grad(lambda p: jnp.dot(describe(params, p), w))(points)

    forwards = jax.jit(jax.vmap(forward, in_axes=(None, 0, 0)))
    projected_grads = jax.jit(jax.vmap(projected_grad, in_axes=(None, 0, 0)))
    structures = jax.jit(jax.vmap(structure))
    self.scalar = scalar
    self.scalar_weights = np.asarray(weights[0], np.float64)
    self.structures = lambda clouds: _in_chunks(structures, 8, clouds)
    self.forwards = lambda clouds, tangents: _in_chunks(
        lambda c, t: forwards(self.params, c, t), 8, clouds, tangents)
    self.projected_grads = lambda clouds, ws: _in_chunks(
        lambda c, w: projected_grads(self.params, c, w), 4, clouds, ws)
    # jax.grad of the scalar w.r.t. the points (`grad`) and, with `weight_grad`, the weights
    # (`weight_grad`, test_gradients.py) from the same program: each takes tens of seconds to
    # compile, and the one for both little more than the one for the points. Without the
    # weights, the points' gradient is a projected gradient (w = the scalar's weights), from the
    # program the search compiles anyway.
    if weight_grad:
      def both_grads(params, points, w):
        return jax.grad(lambda p, q: jnp.dot(describe(p, q), w), argnums=(0, 1))(params, points)

      both_grads = jax.jit(both_grads)
      weights_grad, grad = both_grads(self.params, self.cloud, weights[0])
      self.weight_grad = jax.tree.map(np.asarray, weights_grad)
      # The search's few centres then take this program too, one cloud a call (about 11 s each
      # beside other jobs), rather than compiling the batched projected gradient for them (its
      # first call took about 50 s for three clouds there).
      self.projected_grads = lambda clouds, ws: np.stack([np.asarray(
          both_grads(self.params, c, w)[1]) for c, w in zip(clouds, ws)])
    else:
      grad = self.projected_grads(self.cloud[None], np.asarray(weights, np.float32))[0]
    self.grad = np.asarray(grad)
    self._measure_surfaces()

  def point_jacobians(self, points: list[int]) -> np.ndarray:
    """(len(points), 32, 3) Jacobians of the descriptor w.r.t. each listed point.

    Forward mode, one pass per point and axis (96 for the search's 32 candidates), with the
    search's own compiled program: a forward pass costs about a quarter of a reverse one here
    (measured on the KITTI model, 2-core EPYC), so 96 of them cost less than the 32 reverse
    passes (one per descriptor entry) that give every point's rows at once."""
    tangents = np.zeros((len(points), 3) + self.cloud.shape, np.float32)
    for n, point in enumerate(points):
      tangents[n, :, point] = np.eye(3, dtype=np.float32)
    tangents = tangents.reshape(-1, *self.cloud.shape)
    _, columns = self.forwards(np.repeat(self.cloud[None], len(tangents), 0), tangents)
    return columns.astype(np.float64).reshape(len(points), 3, -1).transpose(0, 2, 1)

  def _measure_surfaces(self) -> None:
    """Each cloud row's distance (m) to its nearest voxel-ball or support-ball surface
    (`self.margins`, inf for rows not in the patch) and the (row, centre) pairs nearer than
    `_NEAR`, from the aligned patch the voxel query reads."""
    preset, cloud, keypoint = self.preset, self.cloud, self.keypoint
    rows, _ = patches_lib.neighbour_indices(cloud, keypoint, preset, key=self.key)
    offsets, _ = patches_lib.extract_patches(cloud, keypoint, preset, key=self.key)
    aligned = spatial_transformer.aligned_patch(offsets[0], jnp.asarray(keypoint[0]),
                                                preset.use_reference_axis)
    self.rows = rows = np.asarray(rows[0])
    self.offsets = np.asarray(offsets[0], np.float64)
    self.aligned = aligned = np.asarray(aligned, np.float64)
    self.centres = centres = voxel_query.voxel_centres(preset).astype(np.float64)
    row_margin = np.empty(len(rows))
    near_rows, near_centres = [], []
    for start in range(0, len(rows), 128):
      distance = np.linalg.norm(aligned[start:start + 128, None, :] - centres[None], axis=-1)
      signed = distance - preset.voxel_radius
      row_margin[start:start + 128] = np.abs(signed).min(axis=1)
      r, c = np.nonzero(np.abs(signed) < _NEAR)
      near_rows.append(r + start)
      near_centres.append(c)
    self.near_rows, self.near_centres = np.concatenate(near_rows), np.concatenate(near_centres)
    self.near_inside = (np.linalg.norm(aligned[self.near_rows] - centres[self.near_centres],
                                       axis=1) < preset.voxel_radius)
    support = np.abs(np.linalg.norm(cloud.astype(np.float64) - keypoint.astype(np.float64),
                                    axis=1) - preset.support_radius)
    margins = np.full(len(cloud), np.inf)
    np.minimum.at(margins, rows[rows >= 0], row_margin[rows >= 0])
    self.margins = np.minimum(margins, support)

  def _frame_safe(self, point: int, direction: np.ndarray, eps: float) -> tuple[float, bool]:
    """eps cut so the other points move < _OTHERS_MOVE, and whether none of them crosses."""
    if not self.preset.use_reference_axis:
      return eps, True  # no reference axis (KITTI): moving a point moves no other
    own = self.rows == point
    keypoint = self.keypoint[0].astype(np.float64)

    def others_at(step):
      offsets = self.offsets.copy()
      offsets[own] += step * direction
      return _aligned64(offsets, keypoint)

    base = _aligned64(self.offsets, keypoint)
    moved = max(np.abs(others_at(s * eps) - base)[~own].max() for s in (-1.0, 1.0))
    if moved > _OTHERS_MOVE:
      eps *= _OTHERS_MOVE / moved
    pairs = ~own[self.near_rows]
    rows, centres = self.near_rows[pairs], self.centres[self.near_centres[pairs]]
    for s in (-1.0, 1.0):
      shift = (others_at(s * eps) - base)[rows]
      inside = np.linalg.norm(self.aligned[rows] + shift - centres, axis=1) < \
          self.preset.voxel_radius
      if (inside != self.near_inside[pairs]).any():
        return eps, False
    return eps, True

  def search(self, wanted: int, max_tries: int, seed: int = 0, max_eps: float | None = None,
             min_change: float = 2e-4, max_kink: float = 2e-3, candidates: int = 32,
             num_samples: int = 11, progress=None) -> Search:
    """Compares finite differences with jax.grad on `wanted` random one-point directions.

    A direction moves one of the `candidates` points with the largest gradient (elsewhere the
    derivative is below what float32 finite differences resolve) along a random unit vector, over
    +-eps with eps <= min(max_eps, margin / 3), cut further so the other points stay put.
    `max_eps` defaults to 2e-4 of the support radius (6e-5 m for 3DMatch, 4e-4 m for KITTI).
    """
    if max_eps is None:
      max_eps = 2e-4 * self.preset.support_radius
    cloud, margins = self.cloud, self.margins
    at_keypoint = (cloud == self.keypoint).all(axis=1)
    usable = np.isfinite(margins) & ~at_keypoint
    order = [i for i in np.argsort(-np.linalg.norm(self.grad, axis=1)) if usable[i]]
    order = order[:candidates]
    jacobians = dict(zip(order, self.point_jacobians(order)))
    rng = np.random.default_rng(seed)
    found = Search([])
    samples = np.linspace(-1.0, 1.0, num_samples)
    middle = num_samples // 2
    while len(found.segments) < wanted and found.tried < max_tries:
      # Directions are drawn in rounds and their segments evaluated together.
      drawn = []
      while len(drawn) < 3 * (wanted - len(found.segments)) and found.tried < max_tries:
        found.tried += 1
        point = int(rng.choice(order))
        u = _unit(rng.normal(size=3))
        eps = min(max_eps, margins[point] / 3)
        # The descriptor's derivative along u (its Jacobian) picks the scalar w . descriptor.
        tangent = jacobians[point] @ u
        if eps * np.linalg.norm(tangent) < min_change:
          found.weak += 1
          continue
        eps, safe = self._frame_safe(point, u, eps)
        if not safe:
          found.frame += 1
          continue
        if eps * np.linalg.norm(tangent) < min_change:
          found.weak += 1
          continue
        direction = np.zeros_like(cloud)
        direction[point] = u
        drawn.append((point, eps, direction, tangent))
      if not drawn:
        break
      clouds = np.stack([cloud[None] + (eps * samples.astype(np.float32))[:, None, None] *
                         direction[None] for _, eps, direction, _ in drawn])  # (D, K, N, 3)
      structures = jax.tree.map(lambda s: s.reshape(len(drawn), num_samples, -1),
                                self.structures(clouds.reshape(-1, *cloud.shape)))
      # The network runs on a segment in two steps: its ends and centre first (most segments
      # have a kink, and one shows there), then the other samples of the segments still kink-free,
      # so each segment meets the same test on all K samples as if all had run at once.
      ws = [_unit(tangent) for *_, tangent in drawn]
      values = np.zeros((len(drawn), num_samples, len(ws[0])))
      slopes = np.zeros_like(values)
      ends = np.array(sorted({0, middle, num_samples - 1}))
      rows = [row for row in range(len(drawn))
              if all((s[row] == s[row, :1]).all() for s in structures)]
      found.crossings += len(drawn) - len(rows)

      def kinked(row, subset):
        along, centre = slopes[row, subset] @ ws[row], slopes[row, middle] @ ws[row]
        return np.abs(along - centre).max() > max_kink * abs(centre)

      for subset in (ends, np.setdiff1d(np.arange(num_samples), ends)):
        if rows and len(subset):
          v, d = self.forwards(clouds[rows][:, subset].reshape(-1, *cloud.shape), np.repeat(
              np.stack([drawn[row][2] for row in rows]), len(subset), 0))
          values[np.ix_(rows, subset)] = v.reshape(len(rows), len(subset), -1)
          slopes[np.ix_(rows, subset)] = d.reshape(len(rows), len(subset), -1)
        kept = [row for row in rows if not kinked(row, np.concatenate([ends, subset]))]
        found.kinks += len(rows) - len(kept)
        rows = kept
      accepted = [(row, ws[row]) for row in rows]
      accepted = accepted[:wanted - len(found.segments)]
      if not accepted:
        continue
      grads = self.projected_grads(
          np.stack([clouds[row, middle] for row, _ in accepted]),
          np.stack([w for _, w in accepted]).astype(np.float32)).astype(np.float64)
      for (row, w), grad in zip(accepted, grads):
        point, eps, direction, _ = drawn[row]
        # Both slopes are fitted over the float32 path the samples lie on (its points are the
        # nominal ones rounded, ~3e-8 m): the scalar's values, and jax.grad's linear prediction.
        t = eps * samples
        path = clouds[row, :, point].astype(np.float64) - clouds[row, middle, point]
        numeric = float(np.polyfit(t, values[row] @ w, 1)[0])
        analytic = float(np.polyfit(t, path @ grad[point], 1)[0])
        forward = float(slopes[row, middle] @ w)
        reverse = float(grad[point] @ direction[point])
        found.segments.append(Segment(point, eps, float(margins[point]), numeric, analytic,
                                      forward, reverse))
      if progress is not None:
        progress(found)
    return found
