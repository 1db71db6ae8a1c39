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


def _scan_ordered(m=600, seed=5):
  """Correspondences of a scan stored in scan order (sorted by x, as nearest_correspondences'
  rows follow the source index): every row of the last third lies beyond x = 0.5 m."""
  source, target, truth, inliers = _problem(m, 0.3, seed)
  order = np.argsort(source[:, 0])
  return source[order], target[order], truth, inliers[order]


def test_above_the_cap_no_region_loses_its_rows():
  """The cut kept the first rows: a scan-ordered list lost its whole far end (issue: 8,945 rows
  cut to 8,000, every keypoint beyond x = 8.96 m gone). Kept rows now come from everywhere."""
  source, target, truth, inliers = _scan_ordered()
  settings = sc2.SC2Settings(max_correspondences=400)
  found = sc2.sc2_pcr(source, target, settings)
  assert found.search["kept_by"] == "random" and found.search["num_read"] == 400
  assert found.search["num_correspondences"] == 600 and len(found.inliers) == 600
  far = source[:, 0] > np.quantile(source[:, 0], 2 / 3)
  assert (found.inliers & far).sum() > 0.5 * (inliers & far).sum() * 400 / 600
  rre, rte = _errors(found.transform, truth)
  assert rre < 1.0 and rte < 0.02
  # The first-rows cut it replaces: no inlier of the far end.
  first = sc2.sc2_pcr(source[:400], target[:400], settings)
  assert not (first.inliers & far[:400]).any()
  # A priority keeps the highest, wherever they stand.
  priority = np.where(far, 1.0, 0.0) + np.linspace(0, 0.1, 600)
  kept = sc2.sc2_pcr(source, target, settings, priority=priority)
  assert kept.search["kept_by"] == "priority"
  assert (kept.inliers & far).sum() == (inliers & far).sum()
  with pytest.raises(ValueError, match="priority has 5 values"):
    sc2.sc2_pcr(source, target, settings, priority=np.ones(5))


def test_register_keeps_the_most_distinctive_rows_at_5000_keypoints():
  """Through `estimation.estimate` (what register runs): at 5,000 keypoints a cloud yields up to
  10,000 nearest-both-ways rows, over SC2's 8,000; the kept ones come from every region of a
  scan-ordered cloud (here at a cap of 300 of 600, the same rule)."""
  from spinnet_jax.registration import estimation, metrics  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(7)
  source = rng.uniform(-1.5, 1.5, (300, 3))
  source = source[np.argsort(source[:, 0])]  # stored in scan order along x
  truth = np.eye(4)
  truth[:3, 3] = [0.2, -0.1, 0.05]
  target = source + truth[:3, 3]
  desc = rng.normal(size=(300, 16))
  desc /= np.linalg.norm(desc, axis=1, keepdims=True)
  noisy = desc + rng.normal(0, 0.3, desc.shape)
  corres, ratio = metrics.nearest_correspondences(desc, noisy, with_ratio=True)
  assert len(corres) > 300 and ratio.min() >= 0 and ratio.max() <= 1
  settings = estimation.sc2_settings(0.05)
  import dataclasses  # pylint: disable=g-import-not-at-top
  capped = dataclasses.replace(settings, max_correspondences=len(corres) // 2)
  original = estimation.sc2_settings
  try:
    estimation.sc2_settings = lambda distance: capped
    found = estimation.estimate("sc2", source, target, desc, noisy, np.zeros((0, 2), int),
                                distance=0.05, seed=0)
  finally:
    estimation.sc2_settings = original
  assert found.search["kept_by"] == "priority"
  kept_sources = source[corres[found.inliers, 0]]
  assert kept_sources[:, 0].min() < -1.0 and kept_sources[:, 0].max() > 1.0  # both ends
  rre, rte = _errors(found.transform, truth)
  assert rre < 0.5 and rte < 0.01


def test_a_consensus_on_a_line_cannot_win_and_register_says_so():
  """40 collinear correspondences fit every rotation about their line: SC2 reported 40 of 40
  inliers for a transform 101.5 deg off. Now no hypothesis wins, and `estimate` raises."""
  from spinnet_jax.errors import RegistrationError  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import estimation  # pylint: disable=g-import-not-at-top
  t = np.linspace(-1.0, 1.0, 40)
  source = np.stack([t, 0.5 * t, 0.2 * t], axis=1)
  target = source @ random_rotation(3).T
  target = target - target.mean(0) + source.mean(0)  # a rotation about a point of the line
  line = sc2.sc2_pcr(source, target)
  assert line.search["num_inliers"] == 0 or line.search["degenerate"]
  desc = np.eye(40)
  with pytest.raises(RegistrationError, match="no consensus|along a line"):
    estimation.estimate("sc2", source, target, desc, desc, np.zeros((0, 2), int), distance=0.05,
                        seed=0)
  # A real 3D consensus among them still registers.
  source3, target3, truth, _ = _problem(200, 0.3, seed=8)
  assert not sc2.sc2_pcr(source3, target3).search["degenerate"]


def test_the_runner_up_is_a_different_hypothesis_and_supported_less():
  """Two rigid motions among the correspondences: the winner explains the larger group, the
  runner-up (at least 15 deg / 30 cm away) the smaller one, with its support."""
  rng = np.random.default_rng(9)
  source = rng.uniform(-1.5, 1.5, (300, 3))
  first, second = np.eye(4), np.eye(4)
  first[:3, 3] = [0.3, 0.0, 0.0]
  second[:3, :3] = random_rotation(11)
  target = np.where((np.arange(300) < 120)[:, None], source + first[:3, 3],
                    source @ second[:3, :3].T)
  target[200:] = rng.uniform(-1.5, 1.5, (100, 3))  # outliers
  found = sc2.sc2_pcr(source, target)
  rre, _ = _errors(found.transform, first)
  assert rre < 1.0
  search = found.search
  assert search["runner_up"] is not None
  assert 0 < search["runner_up_support"] < search["winner_support"]
  rival_rre, _ = _errors(search["runner_up"], second)
  assert rival_rre < 2.0
  # One motion only: whatever comes second is far weaker.
  alone = sc2.sc2_pcr(*_problem(300, 0.3, seed=12)[:2]).search
  assert alone["runner_up_support"] < 0.5 * alone["winner_support"]
