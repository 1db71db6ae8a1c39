"""SC2-PCR (spinnet_jax.registration.sc2) against a float64 NumPy oracle, on outliers, padding and
offsets."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax.registration import sc2
from spinnet_jax.datasets.base import random_rotation


def _problem(m=200, inlier_share=0.15, seed=0, noise=0.01):
  """Correspondences of a 3 m room under a known motion: `inlier_share` true, the rest random."""
  rng = np.random.default_rng(seed)
  source = rng.uniform(-1.5, 1.5, (m, 3))
  rotation = random_rotation(rng)
  translation = rng.uniform(-1, 1, 3)
  target = source @ rotation.T + translation + rng.normal(0, noise, (m, 3))
  outlier = rng.random(m) >= inlier_share
  target[outlier] = rng.uniform(-1.5, 1.5, (outlier.sum(), 3)) + translation
  truth = np.eye(4)
  truth[:3, :3], truth[:3, 3] = rotation, translation
  return source, target, truth, ~outlier


def _errors(estimate, truth):
  cos = (np.trace(truth[:3, :3].T @ estimate[:3, :3]) - 1) / 2
  return np.degrees(np.arccos(np.clip(cos, -1, 1))), np.linalg.norm(estimate[:3, 3] - truth[:3, 3])


def _stable_top(values, k):
  """Indices of the k largest, the lower index first among equal values."""
  return np.argsort(-values, kind="stable")[:k]


def _fit(s, t, w):
  w = w / w.sum()
  ms, mt = w @ s, w @ t
  u, _, vt = np.linalg.svd(((t - mt) * w[:, None]).T @ (s - ms))
  r = u @ np.diag([1, 1, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1]) @ vt
  return r, mt - r @ ms


def _power(matrix, iterations):
  v = np.ones(len(matrix))
  for _ in range(iterations):
    v = matrix @ v
    v = v / (np.linalg.norm(v) + 1e-6)
  return v


def oracle(source, target, st: sc2.SC2Settings):
  """SC2-PCR step by step, one seed at a time, in float64 (written from the paper's steps)."""
  m, d = len(source), st.compatibility
  ds = np.linalg.norm(source[:, None] - source[None], axis=-1)
  cross = np.abs(ds - np.linalg.norm(target[:, None] - target[None], axis=-1))
  soft = np.maximum(1 - cross ** 2 / d ** 2, 0)
  hard, tight = (cross < d).astype(float), (cross < d / 2).astype(float)
  score = _power(soft, st.power_iterations)
  local_max = np.array([all(score[i] >= score[j] or ds[i, j] >= st.nms_radius
                            for j in range(m)) for i in range(m)])
  seeds = _stable_top(score + 2.0 * local_max, max(1, int(np.floor(m * st.seed_ratio))))
  best = (-1, None, None)
  for s in seeds:
    second = np.array([hard[s, j] * sum(tight[s, c] * tight[c, j] for c in range(m))
                       for j in range(m)])
    first = _stable_top(second, st.k1)
    c1 = np.abs(np.linalg.norm(source[first][:, None] - source[first][None], axis=-1) -
                np.linalg.norm(target[first][:, None] - target[first][None], axis=-1)) < d
    fine = first[_stable_top(c1[0].astype(float) @ c1.astype(float), st.k2)]
    cf = np.abs(np.linalg.norm(source[fine][:, None] - source[fine][None], axis=-1) -
                np.linalg.norm(target[fine][:, None] - target[fine][None], axis=-1))
    local = np.maximum(1 - cf ** 2 / d ** 2, 0)
    np.fill_diagonal(local, 0)
    w = _power(local, st.power_iterations)
    r, t = _fit(source[fine], target[fine], w / (w.sum() + 1e-6))
    count = int(np.sum(np.linalg.norm(source @ r.T + t - target, axis=1) < st.inlier_distance))
    if count > best[0]:
      best = (count, r, t)
  _, r, t = best
  previous = 0
  for _ in range(st.refine_iterations):
    residual = np.linalg.norm(source @ r.T + t - target, axis=1)
    inlier = residual < st.inlier_distance
    if inlier.sum() == previous or inlier.sum() < 3:
      break
    previous = inlier.sum()
    r, t = _fit(source[inlier], target[inlier],
                1 / (1 + (residual[inlier] / st.inlier_distance) ** 2))
  out = np.eye(4)
  out[:3, :3], out[:3, 3] = r, t
  return out, seeds


@pytest.mark.parametrize("m,share,seed", [(200, 0.15, 0), (120, 0.3, 1), (250, 0.08, 2)])
def test_matches_the_float64_oracle_and_the_truth(m, share, seed):
  source, target, truth, _ = _problem(m, share, seed)
  settings = sc2.SC2Settings()
  found = sc2.sc2_pcr(source, target, settings)
  expected, seeds = oracle(source - source.mean(0), target - target.mean(0), settings)
  assert found.search["num_seeds"] == len(seeds)
  # Same winner: the oracle's transform, un-centred, within float32 arithmetic.
  shift = lambda c: np.block([[np.eye(3), c[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
  expected = shift(target.mean(0)) @ expected @ shift(-source.mean(0))
  rre, rte = _errors(found.transform, expected)
  assert rre < 0.05 and rte < 1e-3, (rre, rte)
  rre, rte = _errors(found.transform, truth)
  assert rre < 1.0 and rte < 0.02, (rre, rte)


def test_finds_few_inliers_among_many_outliers():
  source, target, truth, inliers = _problem(1000, 0.05, seed=3)
  found = sc2.sc2_pcr(source, target)
  rre, rte = _errors(found.transform, truth)
  assert rre < 1.0 and rte < 0.02, (rre, rte)
  assert found.inliers[inliers].mean() > 0.95  # the true inliers are found ...
  assert found.search["num_inliers"] < 2 * inliers.sum()  # ... and few outliers with them


def test_a_georeferenced_offset_gives_the_same_transform():
  source, target, truth, _ = _problem(300, 0.1, seed=4)
  offset = np.array([4e6, 2e6, 0.0])
  at_origin = sc2.sc2_pcr(source, target)
  far = sc2.sc2_pcr(source + offset, target + offset)
  # In the far frame the same motion is T' = shift(o) T shift(-o).
  moved = far.transform.copy()
  moved[:3, 3] = far.transform[:3, 3] - offset + far.transform[:3, :3] @ offset
  rre, rte = _errors(moved, at_origin.transform)
  assert rre < 1e-3 and rte < 1e-3, (rre, rte)
  assert _errors(moved, truth)[1] < 0.02


def test_padded_counts_share_one_program_and_few_rows_give_the_identity():
  before = sc2._sc2._cache_size()  # pylint: disable=protected-access
  for m in (70, 90, 128):  # one bucket of 128 rows
    source, target, truth, _ = _problem(m, 0.4, seed=m)
    rre, rte = _errors(sc2.sc2_pcr(source, target).transform, truth)
    assert rre < 1.0 and rte < 0.02
  assert sc2._sc2._cache_size() - before <= 1  # pylint: disable=protected-access
  few = sc2.sc2_pcr(np.zeros((2, 3)), np.ones((2, 3)))
  assert np.array_equal(few.transform, np.eye(4)) and few.search["num_inliers"] == 0
  assert "num_inliers=0" in repr(few) and "num_matches=2" in repr(few)


def test_bad_input_is_refused():
  with pytest.raises(ValueError, match="matched rows"):
    sc2.sc2_pcr(np.zeros((5, 3)), np.zeros((4, 3)))
  with pytest.raises(ValueError, match="finite"):
    sc2.sc2_pcr(np.full((5, 3), np.nan), np.zeros((5, 3)))
  with pytest.raises(ValueError, match="k2 <= k1"):
    sc2.SC2Settings(k1=10, k2=20)
  assert sc2.SC2Settings().scaled(2.0).inlier_distance == pytest.approx(0.2)
