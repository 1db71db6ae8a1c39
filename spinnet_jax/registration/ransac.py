"""RANSAC on putative correspondences in JAX: open3d's loops of each release family, seeded.

One loop, `ransac`, run with the rules of a `RansacRules`, covers the RANSACs the project uses.
Each named rule set follows one family of open3d releases (`Registration.cpp`,
`RegistrationRANSACBasedOnCorrespondence` and its helpers, read at those releases):

- `PUBLISHED_CORRESPONDENCE`: open3d 0.10/0.11's `registration_ransac_based_on_correspondence`,
  which the 3DMatch script calls with `RANSACConvergenceCriteria(50000, 1000)`: a serial loop of
  `min(max_iteration, max_validation)` samples, no checkers, each hypothesis scored by the share
  of the *given correspondences* within the distance (squared distance strictly below its
  square), ties broken by the lower inlier RMSE; no early exit.
- `PUBLISHED_FEATURES`: `registration_ransac_based_on_feature_matching` of the same releases
  (ETH and KITTI scripts): every source keypoint's nearest target descriptor is its
  correspondence, samples failing the edge-length (0.9) or distance checker are dropped, the
  loop stops after `max_validation` hypotheses passed the checkers (or `max_iteration` samples),
  and a hypothesis is scored by the share of *source keypoints* whose nearest target keypoint
  lies within the distance (ties: lower RMSE).
- `OPEN3D_0_12`: open3d 0.12-0.14 (`max_validation` gave way to `confidence`): the fit, then
  every checker; scoring by the given correspondences as in 0.10; after a hypothesis improves the
  best, the loop stops after ceil(log(1 - confidence) / log(1 - f^n)) samples, f the new best's
  *fitness* (here a correspondence share).
- `OPEN3D_0_15` (= `CURRENT`): open3d 0.15 to 0.20 (what the installed open3d runs): the fit,
  then every checker; scoring by nearest source keypoints (KD-tree, strict `<`); the exit count
  comes from the new best's *correspondence inlier ratio* (the share of the given
  correspondences within the distance), not from the fitness it is ranked by. A ratio of 0 leaves
  the count alone (0.19's guard; 0.15-0.18 exited at once on it).

Hypothesis h draws its `ransac_n` correspondences uniformly with replacement, with
`jax.random.fold_in(key, h)`: the same key gives the same hypotheses whatever the chunk size, on
any backend. The draws cannot match the C++ loops' `std::rand()` / open3d's generator bit for
bit, so one run agrees with open3d in distribution, not sample for sample. Where open3d runs its
loop on several threads (each keeping its own best and exit count, merged at the end), this
loop follows the serial order: the first of equally good hypotheses wins, and sample h runs when
h is below the exit count set by the hypotheses before it. `num_validated` counts exactly the
samples that passed the checkers and ran.

Work is batched: proposals (sample, Kabsch fit, checkers) and scores run for thousands of
hypotheses per jitted call, compiled once per shape (chunk size, correspondence count, keypoint
counts); arithmetic is float32 on coordinates centred in float64 (each cloud on its own mean),
so clouds far from their origin lose nothing. This module does not import open3d.
"""

from __future__ import annotations

import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from spinnet_jax.descriptor import padding
from spinnet_jax.registration import metrics
from spinnet_jax.errors import InputError
from spinnet_jax.registration.result import Registration
# The rule sets are named there; imported here, they read as ransac.CURRENT and so on too.
from spinnet_jax.registration.ransac_rules import (  # noqa: F401
    CURRENT, EXIT_QUANTITIES, OPEN3D_0_12, OPEN3D_0_15, PUBLISHED_CORRESPONDENCE,
    PUBLISHED_FEATURES, SCORINGS, RansacRules)
_CHUNK = 1024  # hypotheses per proposal call
_SLICE = 128  # hypotheses per scoring call
_SCORE_ELEMENTS = 1 << 23  # (hypotheses x source x target) distances per nearest-score step


def kabsch(source: jax.Array, target: jax.Array,
           weights: Optional[jax.Array] = None) -> tuple[jax.Array, jax.Array]:
  """Least-squares rigid fit (Umeyama without scaling) of (..., n, 3) point sets.

  Returns (R (..., 3, 3), t (..., 3)) with target ~ source @ R.T + t; the reflection case is
  corrected as in Eigen's `umeyama`, which open3d's point-to-point estimation calls. `weights`
  (..., n) weigh the rows (zero leaves a row out); None weighs them equally.
  """
  if weights is None:
    weights = jnp.ones(source.shape[:-1], source.dtype)
  w = weights / jnp.maximum(weights.sum(axis=-1, keepdims=True), 1e-12)
  mu_s = jnp.einsum("...n,...ni->...i", w, source)
  mu_t = jnp.einsum("...n,...ni->...i", w, target)
  covariance = jnp.einsum("...n,...ni,...nj->...ij", w, target - mu_t[..., None, :],
                          source - mu_s[..., None, :])
  u, _, vt = jnp.linalg.svd(covariance)
  sign = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
  sign = jnp.where(sign == 0, 1.0, sign)
  d = jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), sign], axis=-1)
  rotation = jnp.einsum("...ij,...j,...jk->...ik", u, d, vt)
  return rotation, mu_t - jnp.einsum("...ij,...j->...i", rotation, mu_s)


def sample_correspondences(key: jax.Array, start: int, count: int, num_correspondences: int,
                           ransac_n: int) -> jax.Array:
  """(count, ransac_n) indices of hypotheses start..start+count-1, uniform with replacement."""
  return _sample(key, jnp.int32(start), count, jnp.int32(num_correspondences), ransac_n)


@functools.partial(jax.jit, static_argnums=(2, 4))
def _sample(key, start, count, population, ransac_n):
  ids = start + jnp.arange(count, dtype=jnp.int32)
  return jax.vmap(lambda h: jax.random.randint(jax.random.fold_in(key, h), (ransac_n,), 0,
                                               population, dtype=jnp.int32))(ids)


@functools.partial(jax.jit, static_argnames=("checkers",))
def _propose(source, target, samples, distance, edge_length, *, checkers: bool):
  """Kabsch fits of (H, n) samples of (M, 3) correspondence rows, and which pass the checkers."""
  s, t = source[samples], target[samples]  # (H, n, 3)
  rotation, translation = kabsch(s, t)
  if not checkers:
    return rotation, translation, jnp.ones(samples.shape[0], bool)
  d_s = jnp.linalg.norm(s[:, :, None] - s[:, None, :], axis=-1)
  d_t = jnp.linalg.norm(t[:, :, None] - t[:, None, :], axis=-1)
  upper = jnp.triu(jnp.ones(d_s.shape[1:], bool), k=1)
  edges_ok = ~jnp.any(upper & ((d_s < d_t * edge_length) | (d_t < d_s * edge_length)), (1, 2))
  moved = jnp.einsum("hij,hnj->hni", rotation, s) + translation[:, None]
  distance_ok = jnp.all(jnp.linalg.norm(t - moved, axis=-1) <= distance, axis=1)
  return rotation, translation, edges_ok & distance_ok


@jax.jit
def _score_correspondences(rotation, translation, source, target, count, distance):
  """(fitness, rmse) per hypothesis: the first `count` correspondences within `distance`."""
  moved = jnp.einsum("hij,mj->hmi", rotation, source) + translation[:, None]
  d2 = jnp.sum((moved - target) ** 2, axis=-1)
  inlier = (d2 < distance * distance) & padding.row_mask(source.shape[0], count)
  good = inlier.sum(axis=1)
  error2 = jnp.where(inlier, d2, 0.0).sum(axis=1)
  return good / count, jnp.where(good > 0, jnp.sqrt(error2 / jnp.maximum(good, 1)), 0.)


@functools.partial(jax.jit, static_argnames=("batch",))
def _score_nearest(rotation, translation, keypoints_s, keypoints_t, count_s, distance, *,
                   batch: int):
  """(fitness, rmse) per hypothesis: of the first `count_s` source keypoints, those with a target
  keypoint within `distance` (padded target rows repeat a real one: no minimum changes)."""

  def one(args):
    r, t = args
    moved = keypoints_s @ r.T + t
    # Differences per coordinate, not |a|^2 + |b|^2 - 2ab: exact, and XLA fuses the sum into
    # the min without storing the (Ks, Kt) distances.
    d2 = sum((moved[:, None, k] - keypoints_t[None, :, k]) ** 2 for k in range(3))
    nearest = jnp.min(d2, axis=1)
    inlier = (nearest < distance * distance) & padding.row_mask(keypoints_s.shape[0], count_s)
    good = inlier.sum()
    error2 = jnp.where(inlier, nearest, 0.0).sum()
    return good / count_s, jnp.where(good > 0, jnp.sqrt(error2 / jnp.maximum(good, 1)), 0.)

  return jax.lax.map(one, (rotation, translation), batch_size=batch)


def _bucket(n: int) -> int:
  """Padded size of n rows or scored hypotheses: a power of two, so few shapes compile."""
  return padding.power_of_two_rows(n, 16)


def ransac(source: np.ndarray, target: np.ndarray, correspondences: np.ndarray, *,
           distance: float, rules: RansacRules = CURRENT, ransac_n: int = 3,
           key: Optional[jax.Array] = None, seed: int = 0,
           source_keypoints: Optional[np.ndarray] = None,
           target_keypoints: Optional[np.ndarray] = None,
           samples: Optional[np.ndarray] = None, runner_up_deg: float = 15.0,
           runner_up_distance: Optional[float] = None) -> Registration:
  """Rigid transform from putative correspondences by RANSAC under `rules`.

  Args:
    source: (Ks, 3) source keypoints.
    target: (Kt, 3) target keypoints.
    correspondences: (M, 2) rows (source index, target index).
    distance: inlier distance (and the distance checker's), in the clouds' units.
    rules: which loop (`PUBLISHED_CORRESPONDENCE`, `PUBLISHED_FEATURES`, `CURRENT` or custom).
    ransac_n: correspondences per sample.
    key: a `jax.random` key; default `jax.random.key(seed)`.
    seed: used when `key` is None.
    source_keypoints, target_keypoints: the clouds "nearest" scoring searches (default `source`
      and `target`).
    samples: (H, ransac_n) row indices into `correspondences` to use instead of drawing (the
      loop then stops after H samples or its caps); for tests and oracles.
    runner_up_deg, runner_up_distance: how far from the winner (rotation, or displacement of
      the source keypoints' centre; default 6 x `distance`, 30 cm at 3DMatch's 5 cm) a
      hypothesis must be to count as its runner-up.

  Returns:
    A `Registration` (estimator "ransac"; `search`: "hypothesis", the index of the chosen
    sample or -1, "num_samples" drawn, "num_validated" passed the checkers and scored,
    "winner_support" the winner's score, "runner_up_support" the best score of a hypothesis that
    far from it (0 if none ran) and "runner_up" its 4x4 transform or None); the identity with
    fitness 0 when there are fewer than `ransac_n` correspondences (as open3d returns) or no
    hypothesis scores above 0.

  Raises:
    InputError: keypoints that are not finite, or correspondences past the keypoints.
  """
  source = np.asarray(source, np.float64).reshape(-1, 3)
  target = np.asarray(target, np.float64).reshape(-1, 3)
  corres = np.asarray(correspondences, np.int64).reshape(-1, 2)
  if ransac_n < 3:
    raise InputError(f"ransac_n must be at least 3, got {ransac_n}.")
  if len(corres) and (corres.min() < 0 or corres[:, 0].max() >= len(source)
                      or corres[:, 1].max() >= len(target)):
    raise InputError(f"correspondences index past the keypoints ({len(source)} source, "
                     f"{len(target)} target).")
  metrics.check_finite("ransac", source=source, target=target,
                       source_keypoints=source_keypoints, target_keypoints=target_keypoints)
  if len(corres) < ransac_n or distance <= 0:
    return _result(np.eye(4), 0.0, 0.0, len(corres), -1, 0, 0)
  key = jax.random.key(seed) if key is None else key
  kp_s = np.asarray(source if source_keypoints is None else source_keypoints, np.float64)
  kp_t = np.asarray(target if target_keypoints is None else target_keypoints, np.float64)
  # Each side centred in float64 before the float32 arithmetic, so that clouds far from their
  # origin (georeferenced scans at 1e6 m) keep millimetres; the transform is un-centred below.
  centre_s, centre_t = source.mean(axis=0), target.mean(axis=0)
  source, target = source - centre_s, target - centre_t
  kp_s, kp_t = kp_s - centre_s, kp_t - centre_t
  # Padded to power-of-two rows (`spinnet_jax.descriptor.padding`), so that pairs with other
  # match and keypoint counts reuse the compiled programs: the rows past each count are never
  # drawn or counted, and repeat a real row where a nearest target is searched.
  rows_s, rows_t = (_pad(a) for a in (source[corres[:, 0]], target[corres[:, 1]]))
  counts = (jnp.int32(len(corres)), jnp.int32(len(kp_s)))
  kp_s, kp_t = _pad(kp_s), _pad(kp_t)
  distance32 = jnp.float32(distance)
  limit = rules.max_iteration if samples is None else min(rules.max_iteration, len(samples))
  cap = rules.max_validation if rules.max_validation is not None else limit
  best = dict(fitness=0.0, rmse=0.0, hypothesis=-1, rotation=None, translation=None,
              rivals=_Rivals(runner_up_deg, 6 * distance if runner_up_distance is None
                             else runner_up_distance))
  exit_at, drawn, validated = limit, 0, 0
  while drawn < min(limit, exit_at) and validated < cap:
    count = min(_CHUNK, limit - drawn)
    if samples is None:
      chunk = _sample(key, jnp.int32(drawn), _CHUNK, counts[0], ransac_n)
    else:
      chunk = np.zeros((_CHUNK, ransac_n), np.int32)
      chunk[:count] = np.asarray(samples[drawn:drawn + count], np.int32)
      chunk = jnp.asarray(chunk)
    rotation, translation, passed = _propose(rows_s, rows_t, chunk, distance32,
                                             jnp.float32(rules.edge_length),
                                             checkers=rules.checkers)
    rotation, translation = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
    passed = np.asarray(passed)[:count]
    order = np.flatnonzero(passed)[:cap - validated]  # the validation cap counts passing samples
    # Scored a slice at a time, so that an early exit does not pay for the rest of the chunk.
    lo, stopped = 0, False
    while lo < len(order) and not stopped:
      # With an early exit, slices of 16, 16, 32, 64, then _SLICE: an exit after a few samples
      # scores few of them. Without one, the chunk at once.
      size = len(order) if rules.confidence >= 1.0 else min(_SLICE, max(16, lo))
      part = order[lo:lo + size]
      lo += len(part)
      if part[0] + drawn >= exit_at:
        break
      scores = _score(rotation, translation, part, rows_s, rows_t, kp_s, kp_t, counts,
                      distance32, rules.scoring, rules.confidence < 1.0)
      exit_at, ran = _walk(best, part + drawn, *scores, exit_at, rules, ransac_n, limit,
                           rotation, translation, part)
      validated += ran
      stopped = ran < len(part)  # the exit fell inside this slice
    if len(order) and validated >= cap:  # open3d stops at once; the rest of the chunk is unused
      drawn += int(order[-1]) + 1
    else:
      drawn += count
    # An early exit below the sample that set it still ran that sample.
    drawn = min(drawn, max(exit_at, best["hypothesis"] + 1))
  if best["hypothesis"] < 0:
    return _result(np.eye(4), 0.0, 0.0, len(corres), -1, drawn, validated)
  uncentre = lambda r, t: _uncentred(r, t, centre_s, centre_t)  # noqa: E731
  rival = best["rivals"].runner_up(best["rotation"], best["translation"])
  return _result(uncentre(best["rotation"], best["translation"]), best["fitness"], best["rmse"],
                 len(corres), best["hypothesis"], drawn, validated,
                 runner_up=None if rival is None else (rival[0], uncentre(*rival[1:])))


def _uncentred(rotation, translation, centre_s, centre_t) -> np.ndarray:
  # x_t - c_t = R (x_s - c_s) + t'  =>  x_t = R x_s + (t' + c_t - R c_s).
  transform = np.eye(4)
  transform[:3, :3] = rotation
  transform[:3, 3] = translation + centre_t - rotation @ centre_s
  return transform


def _result(transform, fitness, rmse, num_matches, hypothesis, drawn, validated,
            runner_up=None) -> Registration:
  return Registration(transform, fitness, rmse, num_matches, estimator="ransac",
                      search={"hypothesis": hypothesis, "num_samples": drawn,
                              "num_validated": validated, "winner_support": fitness,
                              "runner_up_support": 0.0 if runner_up is None else runner_up[0],
                              "runner_up": None if runner_up is None else runner_up[1]})


class _Rivals:
  """The best-scored hypotheses that differ from each other (at most `size`), for the runner-up.

  A hypothesis within `degrees` and `distance` of a kept one with a score at least as high is
  dropped; one that beats its near neighbours replaces them. The runner-up is then the best kept
  hypothesis that far from the winner: exact unless a better hypothesis near the winner
  displaced, from the pool, one that was far from it (then a lower bound).
  """

  def __init__(self, degrees: float, distance: float, size: int = 16):
    self.cos, self.distance, self.size = math.cos(math.radians(degrees)), distance, size
    self.scores, self.rotations, self.translations = [], [], []

  def _near(self, rotation, translation) -> np.ndarray:
    if not self.scores:
      return np.zeros(0, bool)
    rotations, translations = np.asarray(self.rotations), np.asarray(self.translations)
    cos = (np.einsum("ij,kij->k", rotation, rotations) - 1.0) / 2.0
    return (cos >= self.cos) & (np.linalg.norm(translations - translation, axis=1) <
                                self.distance)

  def offer(self, score: float, rotation: np.ndarray, translation: np.ndarray) -> None:
    if score <= 0 or (len(self.scores) >= self.size and score <= min(self.scores)):
      return
    near = self._near(rotation, translation)
    if any(self.scores[i] >= score for i in np.flatnonzero(near)):
      return
    keep = [i for i in range(len(self.scores)) if not near[i]]
    self.scores = [self.scores[i] for i in keep] + [score]
    self.rotations = [self.rotations[i] for i in keep] + [rotation]
    self.translations = [self.translations[i] for i in keep] + [translation]
    if len(self.scores) > self.size:
      drop = int(np.argmin(self.scores))
      for values in (self.scores, self.rotations, self.translations):
        del values[drop]

  def runner_up(self, rotation, translation):
    """(score, rotation, translation) of the best kept hypothesis far from the given one."""
    near = self._near(rotation, translation)
    far = [i for i in range(len(self.scores)) if not near[i]]
    if not far:
      return None
    i = max(far, key=lambda k: self.scores[k])
    return self.scores[i], self.rotations[i], self.translations[i]


def _pad(array: np.ndarray) -> jax.Array:
  """(N, 3) rows padded to a power of two (at least 16) as the package pads, as float32."""
  return jnp.asarray(padding.pad_rows(np.asarray(array, np.float32), _bucket(len(array))))


def _score(rotation, translation, order, rows_s, rows_t, kp_s, kp_t, counts, distance, scoring,
           with_ratio: bool):
  """(fitness, rmse, inlier ratio) of the hypotheses `order` of a chunk, padded to a bucket so
  shapes repeat; the ratio (share of the correspondences within the distance) only where an
  early exit may need it, else None."""
  size = _bucket(len(order))
  take = jnp.asarray(padding.pad_rows(order, size))
  r, t = rotation[take], translation[take]
  ratio = None
  if scoring == "correspondences" or with_ratio:
    ratio, ratio_rmse = _score_correspondences(r, t, rows_s, rows_t, counts[0], distance)
  if scoring == "correspondences":
    fitness, rmse = ratio, ratio_rmse
  else:
    batch = max(1, min(size, _SCORE_ELEMENTS // max(1, kp_s.shape[0] * kp_t.shape[0])))
    fitness, rmse = _score_nearest(r, t, kp_s, kp_t, counts[1], distance, batch=batch)
  cut = lambda a: None if a is None else np.asarray(a, np.float64)[:len(order)]  # noqa: E731
  return cut(fitness), cut(rmse), cut(ratio)


def _walk(best: dict, hypotheses, fitness, rmse, ratio, exit_at: int, rules: RansacRules,
          ransac_n: int, limit: int, rotation, translation, order) -> tuple[int, int]:
  """Runs the scored samples `hypotheses` (ascending) in order with open3d's rule.

  Sample h runs only while h is below the exit count the samples before it set; a run that
  improves the best (higher fitness, or equal fitness and lower RMSE) may lower that count.
  Updates `best`; returns (exit count, how many of these samples ran).
  """
  for i, h in enumerate(hypotheses):
    if h >= exit_at:
      return exit_at, i
    f, r = float(fitness[i]), float(rmse[i])
    best["rivals"].offer(f, rotation[int(order[i])], translation[int(order[i])])
    if f > best["fitness"] or (f == best["fitness"] and r < best["rmse"]):
      best.update(fitness=f, rmse=r, hypothesis=int(h),
                  rotation=np.asarray(rotation[int(order[i])], np.float64),
                  translation=np.asarray(translation[int(order[i])], np.float64))
      if rules.confidence < 1.0:
        quantity = f if rules.exit_from == "fitness" else float(ratio[i])
        exit_at = min(exit_at, _exit_count(quantity, rules.confidence, ransac_n, limit))
  return exit_at, len(hypotheses)


def _exit_count(share: float, confidence: float, ransac_n: int, limit: int) -> int:
  """open3d 0.12+'s early exit: samples after which `confidence` of an all-inlier draw holds,
  ceil(log(1 - confidence) / log(1 - share^n)) when below `limit`; a share of 0 sets none."""
  p = share ** ransac_n
  if p >= 1.0:
    return 0 if confidence > 0 else limit
  if p <= 0.0:
    return limit
  bound = math.log(1.0 - confidence) / math.log(1.0 - p)
  return int(math.ceil(bound)) if bound < limit else limit


def nearest_descriptor_correspondences(source_descriptors: np.ndarray,
                                       target_descriptors: np.ndarray) -> np.ndarray:
  """(Ks, 2) rows (i, nearest target descriptor of i): the feature-matching RANSAC's input."""
  s = jnp.asarray(source_descriptors, jnp.float32)
  t = jnp.asarray(target_descriptors, jnp.float32)
  nearest = np.asarray(_nearest_rows(s, t))
  return np.stack([np.arange(len(nearest)), nearest], axis=1)


@jax.jit
def _nearest_rows(s, t):
  d2 = jnp.sum(s ** 2, 1)[:, None] + jnp.sum(t ** 2, 1)[None] - 2 * s @ t.T
  return jnp.argmin(d2, axis=1)
