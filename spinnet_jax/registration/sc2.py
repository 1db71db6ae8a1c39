"""Second-order spatial compatibility (SC2-PCR) in JAX: a rigid transform from correspondences.

The estimator of Chen et al., *SC2-PCR: A Second Order Spatial Compatibility for Efficient and
Robust Point Cloud Registration* (CVPR 2022), written for this package from the paper and the
authors' description of their code. Instead of drawing random samples, as RANSAC does, it reads
how well every pair of correspondences agrees:

1. First-order compatibility: two correspondences (s_i, t_i), (s_j, t_j) of a rigid motion keep
   their length, so d_ij = | |s_i - s_j| - |t_i - t_j| | is small for two inliers. The soft
   measure max(0, 1 - d_ij^2 / d^2) and the hard one [d_ij < d] (d = `compatibility`).
2. Seeds: the leading eigenvector of the soft matrix (power iteration) scores each
   correspondence; non-maximum suppression within `nms_radius` of the source point keeps the
   local maxima, and the best `seed_ratio` of the correspondences become seeds.
3. Second-order compatibility of a seed s with j: the number of correspondences compatible (at
   d / 2) with both, counted only where s and j are compatible themselves.
4. Each seed's consensus set: the `k1` correspondences of highest second-order compatibility
   with it, then, within those, the `k2` most compatible with the best of them; a weighted
   least-squares fit (weights: the leading eigenvector of the set's soft compatibility, its
   diagonal zeroed) gives one hypothesis per seed. All seeds run at once.
5. The hypothesis with the most correspondences within `inlier_distance` wins, and is refined by
   least squares on its inliers (weights 1 / (1 + (r / inlier_distance)^2)) until the inlier
   count stops changing, at most `refine_iterations` times.

Two additions of this package's: a consensus set whose points lie near a line (its second
principal spread below `min_spread`) cannot win, since every rotation about that line fits it;
and the best hypothesis at least 15 deg / 30 cm from the winner is reported as the runner-up,
with its support, which the verdict reads (a wrong registration often has a rival almost as well
supported; a right one rarely does). Above `max_correspondences` rows, the ones kept are chosen by
a priority (the descriptors' ratio test, from `register`) or at random, never by position.

The defaults are the authors' 3DMatch settings (0.10 m distances, 20 % seeds, k1 = 30, k2 = 20,
10 power iterations, 20 refinements). Where their code leaves a choice to the order of ties (seed
slots beyond the local maxima), this module fills them with the best-scored remaining
correspondences.

Correspondence rows are padded to a power of two (masked), so pairs with other counts reuse the
compiled program; coordinates are centred in float64 before the float32 arithmetic, so clouds
far from their origin (georeferenced scans) lose nothing. This module does not import open3d.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import padding
from spinnet_jax.registration import ransac
from spinnet_jax.registration.result import Registration
from spinnet_jax.errors import InputError


@dataclasses.dataclass(frozen=True)
class SC2Settings:
  """SC2-PCR's parameters (defaults: the authors' 3DMatch configuration, in metres).

  Attributes:
    inlier_distance: a correspondence is an inlier of a hypothesis within this distance.
    compatibility: d of the compatibility measures (second order at d / 2).
    nms_radius: seeds are local maxima of the eigenvector score within this source distance.
    seed_ratio: seeds per correspondence.
    k1: first consensus set size.
    k2: second (final) consensus set size.
    power_iterations: power iterations for each leading eigenvector.
    refine_iterations: least-squares refinements of the winner at most.
    max_correspondences: at most this many correspondences are read; beyond it, those whose
      descriptors are least ambiguous are kept (`sc2_pcr`'s `priority`), never the first rows.
    runner_up_deg, runner_up_distance: a hypothesis this far from the winner (rotation, or the
      displacement of the correspondences' centre) competes as the runner-up, whose support
      the verdict reads (15 deg / 30 cm: the 3DMatch success thresholds).
    min_spread: a consensus set whose source points lie within this distance of a line (second
      principal spread below it) leaves the rotation about that line free: it cannot win.
  """

  inlier_distance: float = 0.10
  compatibility: float = 0.10
  nms_radius: float = 0.10
  seed_ratio: float = 0.2
  k1: int = 30
  k2: int = 20
  power_iterations: int = 10
  refine_iterations: int = 20
  max_correspondences: int = 8000
  runner_up_deg: float = 15.0
  runner_up_distance: float = 0.30
  min_spread: float = 0.05

  def __post_init__(self):
    if min(self.inlier_distance, self.compatibility, self.nms_radius) <= 0:
      raise InputError("SC2Settings distances must be positive; got inlier_distance "
                       f"{self.inlier_distance}, compatibility {self.compatibility}, "
                       f"nms_radius {self.nms_radius}.")
    if not 0 < self.seed_ratio <= 1 or self.k1 < 3 or not 3 <= self.k2 <= self.k1:
      raise InputError(f"SC2Settings needs 0 < seed_ratio <= 1 and 3 <= k2 <= k1; got "
                       f"{self.seed_ratio}, k1 {self.k1}, k2 {self.k2}.")
    if self.power_iterations < 1 or self.refine_iterations < 0 or self.max_correspondences < 3:
      raise InputError("SC2Settings needs power_iterations >= 1, refine_iterations >= 0 and "
                       "max_correspondences >= 3.")

  def scaled(self, factor: float) -> "SC2Settings":
    """The same settings with every distance multiplied by `factor` (another preset's scale)."""
    return dataclasses.replace(self, inlier_distance=self.inlier_distance * factor,
                               compatibility=self.compatibility * factor,
                               nms_radius=self.nms_radius * factor,
                               runner_up_distance=self.runner_up_distance * factor,
                               min_spread=self.min_spread * factor)


def _leading_eigenvector(matrix: jax.Array, iterations: int) -> jax.Array:
  """Power iteration from the ones vector on (..., n, n), normalised each step."""
  v = jnp.ones(matrix.shape[:-1], matrix.dtype)

  def step(_, v):
    v = jnp.einsum("...ij,...j->...i", matrix, v)
    return v / (jnp.linalg.norm(v, axis=-1, keepdims=True) + 1e-6)

  return jax.lax.fori_loop(0, iterations, step, v)


def _pairwise(points: jax.Array) -> jax.Array:
  return jnp.sqrt(jnp.maximum(jnp.sum((points[..., :, None, :] - points[..., None, :, :]) ** 2,
                                      axis=-1), 0.0))


def _second_spread(points: jax.Array, weights: jax.Array) -> jax.Array:
  """The second principal spread (standard deviation) of (..., n, 3) points weighted by
  (..., n): about 0 when they lie on a line, which leaves a rotation about it undetermined."""
  w = weights / jnp.maximum(weights.sum(axis=-1, keepdims=True), 1e-12)
  mean = jnp.einsum("...n,...ni->...i", w, points)
  centred = points - mean[..., None, :]
  covariance = jnp.einsum("...n,...ni,...nj->...ij", w, centred, centred)
  return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(covariance)[..., 1], 0.0))


@functools.partial(jax.jit, static_argnames=("num_seeds", "k1", "k2", "power_iterations",
                                             "refine_iterations"))
def _sc2(source, target, count, inlier_distance, compatibility, nms_radius, seed_ratio,
         runner_up_cos, runner_up_distance, min_spread, *,
         num_seeds: int, k1: int, k2: int, power_iterations: int, refine_iterations: int):
  """The whole estimator on (N, 3) padded, centred float32 rows of which `count` are real."""
  n = source.shape[0]
  valid = padding.row_mask(n, count)
  pair_valid = valid[:, None] & valid[None, :]
  d_source = _pairwise(source)
  cross = jnp.abs(d_source - _pairwise(target))
  soft = jnp.where(pair_valid, jnp.maximum(1.0 - cross ** 2 / compatibility ** 2, 0.0), 0.0)
  hard = (pair_valid & (cross < compatibility)).astype(jnp.float32)
  tight = (pair_valid & (cross < compatibility / 2)).astype(jnp.float32)

  # Seeds: local maxima of the eigenvector score within nms_radius, best first, then the rest.
  score = _leading_eigenvector(soft, power_iterations)
  local_max = jnp.all((score[:, None] >= score[None, :]) | (d_source >= nms_radius) | ~valid[None],
                      axis=1)
  rank_key = jnp.where(valid, score + 2.0 * local_max, -1.0)
  _, seeds = jax.lax.top_k(rank_key, num_seeds)
  wanted = jnp.maximum(jnp.floor(count * seed_ratio), 1).astype(jnp.int32)
  seed_ok = (jnp.arange(num_seeds) < wanted) & valid[seeds]

  # Second-order compatibility of each seed with every correspondence.
  second = (tight[seeds] @ tight) * hard[seeds]  # (S, N)
  second = jnp.where(valid[None], second, -1.0)
  _, first_set = jax.lax.top_k(second, k1)  # (S, k1)
  set_ok = valid[first_set]
  s1, t1 = source[first_set], target[first_set]  # (S, k1, 3)
  pair_ok = set_ok[..., :, None] & set_ok[..., None, :]
  local_hard = (pair_ok & (jnp.abs(_pairwise(s1) - _pairwise(t1)) < compatibility)
                ).astype(jnp.float32)
  local_second = jnp.einsum("sj,sjk->sk", local_hard[:, 0], local_hard)
  local_second = jnp.where(set_ok, local_second, -1.0)
  _, second_set = jax.lax.top_k(local_second, k2)  # (S, k2) into the first set
  fine = jnp.take_along_axis(first_set, second_set, axis=1)
  fine_ok = valid[fine]
  s2, t2 = source[fine], target[fine]  # (S, k2, 3)
  fine_cross = jnp.abs(_pairwise(s2) - _pairwise(t2))
  local_soft = jnp.maximum(1.0 - fine_cross ** 2 / compatibility ** 2, 0.0)
  local_soft = local_soft * (fine_ok[..., :, None] & fine_ok[..., None, :])
  local_soft = local_soft * (1.0 - jnp.eye(k2, dtype=local_soft.dtype))
  weights = _leading_eigenvector(local_soft, power_iterations) * fine_ok
  weights = weights / (weights.sum(axis=-1, keepdims=True) + 1e-6)
  rotation, translation = ransac.kabsch(s2, t2, weights)  # (S, 3, 3), (S, 3)

  def residuals(r, t):
    return jnp.linalg.norm(source @ r.T + t - target, axis=-1)

  moved = jnp.einsum("sij,nj->sni", rotation, source) + translation[:, None]
  inliers = (jnp.linalg.norm(moved - target[None], axis=-1) < inlier_distance) & valid[None]
  # A consensus set on a line fits every rotation about it (40 of 40 inliers at any angle):
  # such a hypothesis does not compete.
  spread = _second_spread(s2, fine_ok.astype(jnp.float32))
  counts = jnp.where(seed_ok & (spread >= min_spread), inliers.sum(axis=1), -1)
  best = jnp.argmax(counts)
  has_winner = counts[best] >= 0
  r, t = rotation[best], translation[best]
  # The runner-up: the best-supported hypothesis at least runner_up_deg or runner_up_distance
  # (the correspondences' centre, the origin of these centred rows) from the winner.
  cos = (jnp.einsum("ij,sij->s", r, rotation) - 1.0) / 2.0
  far = (cos < runner_up_cos) | (jnp.linalg.norm(translation - t, axis=-1) >= runner_up_distance)
  rival_counts = jnp.where(far, counts, -1)
  rival = jnp.argmax(rival_counts)

  def refine(state):
    r, t, previous, i, _ = state
    residual = residuals(r, t)
    inlier = (residual < inlier_distance) & valid
    found = inlier.sum()
    w = jnp.where(inlier, 1.0 / (1.0 + (residual / inlier_distance) ** 2), 0.0)
    r_new, t_new = ransac.kabsch(source, target, w)
    changed = (found != previous) & (found >= 3)
    return (jnp.where(changed, r_new, r), jnp.where(changed, t_new, t), found, i + 1, changed)

  r, t, _, _, _ = jax.lax.while_loop(lambda s: s[4] & (s[3] < refine_iterations), refine,
                                     (r, t, jnp.int32(0), jnp.int32(0), jnp.bool_(True)))
  final = (residuals(r, t) < inlier_distance) & valid & has_winner
  final_spread = _second_spread(source, final.astype(jnp.float32))
  return dict(rotation=r, translation=t, inliers=final, num_seeds=seed_ok.sum(),
              winner_support=counts[best], spread=final_spread,
              runner_up_support=rival_counts[rival], runner_up_rotation=rotation[rival],
              runner_up_translation=translation[rival])


def bucket(n: int) -> int:
  """Padded row count: a power of two, at least 32 (so k1 = 30 always fits)."""
  return padding.power_of_two_rows(n, 32)


def sc2_pcr(source_points: np.ndarray, target_points: np.ndarray,
            settings: SC2Settings = SC2Settings(), *,
            priority: Optional[np.ndarray] = None) -> Registration:
  """SC2-PCR on M correspondences given as matched rows (source_points[i] ~ target_points[i]).

  Args:
    source_points: (M, 3) source side of each correspondence.
    target_points: (M, 3) target side.
    settings: the estimator's parameters (distances in the clouds' units).
    priority: (M,) which correspondences to keep when M exceeds
      `settings.max_correspondences`: the highest, ties by row. None keeps a seeded uniform
      random subset (seed 0). `register` passes the descriptors' ratio test
      (`metrics.correspondence_priority`). Either way no region of a scan loses its rows for
      standing late in the list.

  Returns:
    A `Registration` (estimator "sc2"): fitness the share of the kept correspondences within the
    inlier distance, `inliers` which of the M rows they are, `search` "num_seeds",
    "num_inliers", "num_correspondences" (M), "num_read" (kept), "kept_by" ("all", "priority"
    or "random"), "winner_support" (the winner's inliers among the rows read),
    "runner_up_support" (those of the best hypothesis at least `runner_up_deg` /
    `runner_up_distance` from it: among the winner's pass's seeds, or the winner of a second
    pass on the rows the winner leaves unexplained; 0 when there is none), "runner_up" (its
    4x4 transform or None), "spread" (the inliers' second
    principal spread, in the clouds' units) and "degenerate" (the inliers lie near a line: the
    rotation about it is not determined, and `register` refuses it). The identity with no
    inliers when there are fewer than 3 correspondences or every consensus set is degenerate.
  """
  source = np.asarray(source_points, np.float64).reshape(-1, 3)
  target = np.asarray(target_points, np.float64).reshape(-1, 3)
  if len(source) != len(target):
    raise InputError(f"sc2_pcr needs matched rows: {len(source)} source and {len(target)} "
                     "target points.")
  if not (np.all(np.isfinite(source)) and np.all(np.isfinite(target))):
    raise InputError("sc2_pcr: correspondence coordinates must be finite (found NaN or inf).")
  total = len(source)
  kept, kept_by = keep_rows(total, settings.max_correspondences, priority)
  source, target = source[kept], target[kept]
  m = len(source)
  info = {"num_correspondences": total, "num_read": m, "kept_by": kept_by}
  if m < 3:
    return _result(np.eye(4), source, target, np.zeros(m, bool), kept, total, info)
  # Centred in float64, then float32: the arithmetic sees metres around zero at any offset.
  centre_s, centre_t = source.mean(axis=0), target.mean(axis=0)
  local_s, local_t = source - centre_s, target - centre_t
  out = _run(local_s, local_t, settings)
  winner = _transform(out["rotation"], out["translation"])
  inliers = out["inliers"]
  rival = _runner_up(local_s, local_t, winner, inliers, out, settings)
  uncentre = lambda t: _shift(centre_t) @ t @ _shift(-centre_s)  # noqa: E731
  info.update(num_seeds=int(out["num_seeds"]), winner_support=int(inliers.sum()),
              runner_up_support=0 if rival is None else rival[0],
              runner_up=None if rival is None else uncentre(rival[1]),
              spread=float(out["spread"]),
              degenerate=bool(inliers.sum() >= 3 and float(out["spread"]) < settings.min_spread))
  return _result(uncentre(winner), source, target, inliers, kept, total, info)


def _run(source: np.ndarray, target: np.ndarray, settings: SC2Settings) -> dict:
  """One SC2 pass on (m, 3) centred float64 rows, padded to a bucket; numpy results over m."""
  m = len(source)
  size = bucket(m)
  rows_s = padding.pad_rows(source.astype(np.float32), size)
  rows_t = padding.pad_rows(target.astype(np.float32), size)
  k1 = min(settings.k1, size)
  num_seeds = max(1, min(size, math.ceil(size * settings.seed_ratio)))
  out = _sc2(
      jnp.asarray(rows_s), jnp.asarray(rows_t), jnp.int32(m),
      jnp.float32(settings.inlier_distance), jnp.float32(settings.compatibility),
      jnp.float32(settings.nms_radius), jnp.float32(settings.seed_ratio),
      jnp.float32(math.cos(math.radians(settings.runner_up_deg))),
      jnp.float32(settings.runner_up_distance), jnp.float32(settings.min_spread),
      num_seeds=num_seeds, k1=k1, k2=min(settings.k2, k1),
      power_iterations=settings.power_iterations, refine_iterations=settings.refine_iterations)
  out = jax.tree_util.tree_map(np.asarray, out)
  out["inliers"] = out["inliers"][:m]
  return out


def _runner_up(source, target, winner, inliers, out, settings):
  """(support, 4x4) of the best hypothesis at least runner_up_deg / runner_up_distance from the
  winner, or None: the best such hypothesis among the winner's pass's seeds, or the winner of a
  second pass on the correspondences the winner leaves unexplained (beyond twice the inlier
  distance), whichever explains more of all the correspondences."""
  candidates = []
  if int(out["runner_up_support"]) > 0:
    candidates.append(_transform(out["runner_up_rotation"], out["runner_up_translation"]))
  residual = np.linalg.norm(source @ winner[:3, :3].T + winner[:3, 3] - target, axis=1)
  rest = residual >= 2 * settings.inlier_distance
  if rest.sum() >= 3 and inliers.any():
    second = _run(source[rest], target[rest], settings)
    if second["inliers"].sum() >= 3:
      candidates.append(_transform(second["rotation"], second["translation"]))
  best = None
  cos_limit = math.cos(math.radians(settings.runner_up_deg))
  for candidate in candidates:
    cos = (np.trace(winner[:3, :3].T @ candidate[:3, :3]) - 1.0) / 2.0
    if cos >= cos_limit and np.linalg.norm(candidate[:3, 3] - winner[:3, 3]) < \
        settings.runner_up_distance:
      continue  # the same motion, not a rival
    moved = source @ candidate[:3, :3].T + candidate[:3, 3]
    support = int(np.sum(np.linalg.norm(moved - target, axis=1) < settings.inlier_distance))
    if support > 0 and (best is None or support > best[0]):
      best = (support, candidate)
  return best


def _transform(rotation, translation) -> np.ndarray:
  out = np.eye(4)
  out[:3, :3] = np.asarray(rotation, np.float64)
  out[:3, 3] = np.asarray(translation, np.float64)
  return out


def _shift(offset: np.ndarray) -> np.ndarray:
  out = np.eye(4)
  out[:3, 3] = offset
  return out


def keep_rows(total: int, limit: int, priority: Optional[np.ndarray]) -> tuple[np.ndarray, str]:
  """The rows SC2 reads of `total` correspondences, in row order, and by which rule."""
  if total <= limit:
    return np.arange(total), "all"
  if priority is not None:
    priority = np.asarray(priority, np.float64).reshape(-1)
    if len(priority) != total:
      raise InputError(f"sc2_pcr: priority has {len(priority)} values for {total} "
                       "correspondences.")
    # Highest first, ties by row (a stable sort of the negated priorities).
    return np.sort(np.argsort(-priority, kind="stable")[:limit]), "priority"
  return np.sort(np.random.default_rng(0).permutation(total)[:limit]), "random"


def _result(transform: np.ndarray, source: np.ndarray, target: np.ndarray, inliers: np.ndarray,
            kept: np.ndarray, total: int, info: dict) -> Registration:
  """The `Registration` of SC2-PCR's transform on the (m, 3) float64 rows it read, `inliers`
  reported over all `total` rows (`kept` says which it read)."""
  inliers = np.asarray(inliers, bool)
  residual = np.linalg.norm(source @ transform[:3, :3].T + transform[:3, 3] - target, axis=1)
  rmse = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else 0.0
  every = np.zeros(total, bool)
  every[kept] = inliers
  search = {"num_seeds": 0, "winner_support": 0, "runner_up_support": 0, "runner_up": None,
            "spread": 0.0, "degenerate": False, **info, "num_inliers": int(inliers.sum())}
  return Registration(transform, float(inliers.mean()) if len(inliers) else 0.0, rmse,
                      total, estimator="sc2", inliers=every, search=search)
