"""The JAX RANSAC against a NumPy oracle of open3d's loops, and the old scoring against today's."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from spinnet_jax.registration import ransac
from spinnet_jax.datasets.base import random_rotation


def _umeyama(s, t):
  mu_s, mu_t = s.mean(0), t.mean(0)
  u, _, vt = np.linalg.svd((t - mu_t).T @ (s - mu_s))
  d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0])
  r = u @ d @ vt
  return r, mu_t - r @ mu_s


def oracle(source, target, corres, samples, distance, rules, ransac_n=3):
  """open3d's loop, serially, in float64, on the given samples: (hypothesis, fitness, drawn,
  validated). Written from open3d's Registration.cpp, not from spinnet_jax.registration.ransac:
  sample itr runs while itr < est_k; est_k starts at max_iteration and, when a run improves the
  best, drops to ceil(log(1 - confidence) / log(1 - x^n)) if that is smaller, where x is the new
  best's fitness (0.12-0.14) or its share of correspondences within the distance (0.15+); a share of
  0 leaves est_k alone (0.19's guard)."""
  limit = min(rules.max_iteration, len(samples))
  cap = rules.max_validation or limit
  best_f, best_r, best_h = 0.0, 0.0, -1
  est_k, validated, drawn = limit, 0, 0
  for itr in range(limit):
    if itr >= est_k or validated >= cap:
      break
    drawn = itr + 1
    rows = corres[samples[itr]]
    s, t = source[rows[:, 0]], target[rows[:, 1]]
    r, tr = _umeyama(s, t)
    if rules.checkers:
      ds = np.linalg.norm(s[:, None] - s[None], axis=-1)
      dt = np.linalg.norm(t[:, None] - t[None], axis=-1)
      iu = np.triu_indices(ransac_n, 1)
      if np.any((ds[iu] < dt[iu] * rules.edge_length) | (dt[iu] < ds[iu] * rules.edge_length)):
        continue
      if np.any(np.linalg.norm(t - (s @ r.T + tr), axis=1) > distance):
        continue
    validated += 1
    corr_d2 = np.sum((source[corres[:, 0]] @ r.T + tr - target[corres[:, 1]]) ** 2, axis=1)
    if rules.scoring == "correspondences":
      d2, total = corr_d2, len(corres)
    else:
      moved = source @ r.T + tr
      d2 = np.min(np.sum((moved[:, None] - target[None]) ** 2, axis=-1), axis=1)
      total = len(source)
    inlier = d2 < distance ** 2
    f = inlier.sum() / total
    rm = math.sqrt(d2[inlier].sum() / inlier.sum()) if inlier.any() else 0.0
    if f > best_f or (f == best_f and rm < best_r):
      best_f, best_r, best_h = f, rm, itr
      if rules.confidence < 1:
        x = f if rules.exit_from == "fitness" else np.mean(corr_d2 < distance ** 2)
        if x > 0:
          k = (math.log(1 - rules.confidence) / math.log(1 - x ** ransac_n)
               if x < 1 else 0.0)
          if k < rules.max_iteration:
            est_k = min(est_k, math.ceil(k))
  return best_h, best_f, drawn, validated


def _passes_checkers(source, target, rows, distance, rules) -> bool:
  """open3d's edge-length and distance checkers on one sample (True without checkers)."""
  if not rules.checkers:
    return True
  s, t = source[rows[:, 0]], target[rows[:, 1]]
  for i in range(len(s)):
    for j in range(i + 1, len(s)):
      ds, dt = np.linalg.norm(s[i] - s[j]), np.linalg.norm(t[i] - t[j])
      if ds < dt * rules.edge_length or dt < ds * rules.edge_length:
        return False
  r, tr = _umeyama(s, t)
  return bool(np.all(np.linalg.norm(t - (s @ r.T + tr), axis=1) <= distance))


def _scene(seed=0, n=120, outliers=0.6):
  rng = np.random.default_rng(seed)
  source = rng.uniform(-1, 1, (n, 3)) * [2.0, 1.5, 1.0]
  truth = np.eye(4)
  truth[:3, :3], truth[:3, 3] = random_rotation(seed + 1), (0.3, -0.2, 0.5)
  target = source @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.005, (n, 3))
  corres = np.stack([np.arange(n), np.arange(n)], 1)
  wrong = rng.random(n) < outliers
  corres[wrong, 1] = rng.integers(0, n, wrong.sum())
  return source, target, corres, truth


@pytest.mark.parametrize("rules,outliers,exits", [
    (ransac.PUBLISHED_CORRESPONDENCE, 0.6, False),
    (ransac.RansacRules(scoring="nearest", checkers=True, max_iteration=3000, max_validation=40),
     0.6, False),
    (ransac.RansacRules(scoring="nearest", checkers=True, max_iteration=3000, confidence=0.99),
     0.6, True),
    (ransac.RansacRules(scoring="nearest", checkers=True, max_iteration=3000, confidence=0.9),
     0.3, True),
    (dataclasses.replace(ransac.OPEN3D_0_12, max_iteration=3000, confidence=0.99), 0.6, True),
    (dataclasses.replace(ransac.OPEN3D_0_12, max_iteration=3000, confidence=0.5), 0.3, True),
], ids=["published_correspondence", "published_features", "current_0.99", "current_0.9",
        "open3d_0.12_0.99", "open3d_0.12_0.5"])
def test_matches_the_numpy_oracle_on_the_same_samples(rules, outliers, exits):
  source, target, corres, _ = _scene(outliers=outliers)
  # 200 extra source keypoints in no correspondence: the nearest fitness is then far below the
  # correspondences' inlier ratio, so the two exit rules give different counts.
  source = np.concatenate([source, np.random.default_rng(9).uniform(5, 6, (200, 3))])
  samples = np.random.default_rng(5).integers(0, len(corres), (3000, 3))
  got = ransac.ransac(source, target, corres, distance=0.05, rules=rules, samples=samples)
  hypothesis, fitness, drawn, validated = oracle(source, target, corres, samples, 0.05, rules)
  assert got.search["hypothesis"] == hypothesis
  assert got.fitness == pytest.approx(fitness, abs=1e-6)
  assert got.search["num_samples"] == drawn
  assert got.search["num_validated"] == validated
  if exits:  # the early exit fired, after some samples ran
    assert 0 < validated and drawn < 3000
  else:  # the caps alone stop it: count what they allow, sample by sample, independently
    passing = [_passes_checkers(source, target, corres[rows], 0.05, rules) for rows in samples]
    cap = rules.max_validation or len(samples)
    expected_validated = min(cap, sum(passing))
    expected_drawn = (int(np.flatnonzero(passing)[cap - 1]) + 1 if sum(passing) >= cap
                      else len(samples))
    assert (drawn, validated) == (expected_drawn, expected_validated)
    assert got.search["num_samples"] == expected_drawn


def test_the_exit_comes_from_the_inlier_ratio_not_the_fitness():
  """open3d 0.15+: ranked by nearest-keypoint fitness (low here: most source keypoints have no
  partner), stopped by the correspondences' inlier ratio (high): an early stop."""
  source, target, corres, _ = _scene(outliers=0.2)
  source = np.concatenate([source, np.random.default_rng(9).uniform(5, 6, (600, 3))])
  now = ransac.ransac(source, target, corres, distance=0.05, seed=0, rules=dataclasses.replace(
      ransac.CURRENT, max_iteration=20_000))
  old = ransac.ransac(source, target, corres, distance=0.05, seed=0, rules=dataclasses.replace(
      ransac.CURRENT, max_iteration=20_000, exit_from="fitness"))
  assert now.fitness < 0.2  # ~96 of 720 source keypoints
  assert now.search["num_samples"] < 100 < old.search["num_samples"]


def test_validation_cap_counts_only_samples_that_pass_the_checkers():
  source, target, corres, _ = _scene(outliers=0.8)
  rules = ransac.RansacRules(checkers=True, max_iteration=20_000, max_validation=25)
  result = ransac.ransac(source, target, corres, distance=0.05, rules=rules, seed=3)
  assert result.search["num_validated"] == 25
  assert result.search["num_samples"] > 25  # most samples of an 80 % outlier set fail the checkers


def test_recovers_the_transform_and_is_reproducible():
  source, target, corres, truth = _scene()
  for rules in (ransac.PUBLISHED_CORRESPONDENCE, ransac.PUBLISHED_FEATURES, ransac.CURRENT):
    result = ransac.ransac(source, target, corres, distance=0.05, rules=rules, seed=0)
    assert np.abs(result.transform - truth).max() < 0.02
    again = ransac.ransac(source, target, corres, distance=0.05, rules=rules, seed=0)
    np.testing.assert_array_equal(result.transform, again.transform)
  other = ransac.ransac(source, target, corres, distance=0.05, seed=1,
                        rules=ransac.PUBLISHED_CORRESPONDENCE)
  assert other.search != result.search or not np.array_equal(other.transform, result.transform)


def test_samples_do_not_depend_on_the_chunk():
  import jax  # pylint: disable=g-import-not-at-top
  key = jax.random.key(7)
  whole = np.asarray(ransac.sample_correspondences(key, 0, 64, 50, 3))
  tail = np.asarray(ransac.sample_correspondences(key, 32, 32, 50, 3))
  np.testing.assert_array_equal(whole[32:], tail)
  assert whole.min() >= 0 and whole.max() < 50


def _two_consensus_case():
  """Group A (20 correspondences) agrees on T_A; group B (10) on T_B, which 200 further source
  keypoints (in no correspondence) also follow: correspondence scoring prefers T_A (20/30),
  nearest-keypoint scoring T_B (210/230)."""
  c, s = math.cos(1.0), math.sin(1.0)
  return _consensus_groups(0, 20, 10, 200, np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]),
                           np.array([3.0, 0, 0]))


def _consensus_groups(seed, num_a, num_b, num_extra, rotation_b, shift_b):
  """Group A (num_a correspondences) follows the identity, group B (num_b) and num_extra source
  keypoints in no correspondence follow (rotation_b, shift_b)."""
  rng = np.random.default_rng(seed)
  a, b = rng.uniform(-1, 1, (num_a, 3)), rng.uniform(-1, 1, (num_b, 3))
  extra = rng.uniform(-1, 1, (num_extra, 3))
  source = np.concatenate([a, b, extra])
  target = np.concatenate([a, b @ rotation_b.T + shift_b, extra @ rotation_b.T + shift_b])
  corres = np.stack([np.arange(num_a + num_b), np.arange(num_a + num_b)], 1)
  return source, target, corres, rotation_b


def test_published_scoring_picks_the_old_hypothesis_where_todays_picks_another():
  source, target, corres, rotation_b = _two_consensus_case()
  rules_current = ransac.RansacRules(scoring="nearest", checkers=False, max_iteration=1000)
  old = ransac.ransac(source, target, corres, distance=0.05, seed=0,
                      rules=ransac.PUBLISHED_CORRESPONDENCE)
  new = ransac.ransac(source, target, corres, distance=0.05, seed=0, rules=rules_current)
  np.testing.assert_allclose(old.transform, np.eye(4), atol=1e-4)  # T_A
  assert old.fitness == pytest.approx(20 / 30)
  np.testing.assert_allclose(new.transform[:3, :3], rotation_b, atol=1e-4)  # T_B
  assert new.fitness == pytest.approx(210 / 230)


def test_the_installed_open3d_scores_as_todays_rule():
  """The reason the published path cannot call open3d: its RANSAC picks T_B here."""
  o3d = pytest.importorskip("open3d")
  reg = o3d.pipelines.registration
  source, target, corres, rotation_b = _two_consensus_case()
  cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
  result = reg.registration_ransac_based_on_correspondence(
      source=cloud(source), target=cloud(target), corres=o3d.utility.Vector2iVector(corres),
      max_correspondence_distance=0.05,
      estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=False), ransac_n=3,
      checkers=[], criteria=reg.RANSACConvergenceCriteria(max_iteration=1000, confidence=1.0))
  np.testing.assert_allclose(np.asarray(result.transformation)[:3, :3], rotation_b, atol=1e-4)


def test_too_few_correspondences_give_the_identity_and_bad_rows_an_error():
  source, target, corres, _ = _scene()
  result = ransac.ransac(source, target, corres[:2], distance=0.05)
  np.testing.assert_array_equal(result.transform, np.eye(4))
  assert result.fitness == 0 and result.search["hypothesis"] == -1
  with pytest.raises(ValueError, match="index past"):
    ransac.ransac(source, target, corres + len(source), distance=0.05)
  with pytest.raises(ValueError, match="scoring"):
    ransac.RansacRules(scoring="best")


def test_nearest_descriptor_correspondences():
  rng = np.random.default_rng(0)
  target = rng.normal(size=(30, 8))
  perm = rng.permutation(30)
  rows = ransac.nearest_descriptor_correspondences(target[perm] + 1e-3, target)
  np.testing.assert_array_equal(rows, np.stack([np.arange(30), perm], 1))


def _exit_rule_case():
  """90 correspondences follow T_A (the identity) and 10 follow T_B, which 600 further source
  keypoints (in no correspondence) follow too. Nearest-keypoint fitness prefers T_B (610 of 700
  against 90), but T_A's correspondence inlier ratio (0.9) stops the loop after ~6 samples, long
  before a sample of three T_B rows (one in 1,000) is drawn; an exit from T_A's fitness (0.13)
  would run ~4,000 samples and find T_B."""
  c, s = math.cos(0.7), math.sin(0.7)
  return _consensus_groups(1, 90, 10, 600, np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
                           np.array([0.0, 4.0, 0]))


def test_the_exit_rule_against_the_installed_open3d_below_confidence_1():
  o3d = pytest.importorskip("open3d")
  reg = o3d.pipelines.registration
  source, target, corres, rotation_b = _exit_rule_case()
  rules = dataclasses.replace(ransac.CURRENT, max_iteration=100_000, confidence=0.9999)
  ours = ransac.ransac(source, target, corres, distance=0.05, seed=0, rules=rules)
  by_fitness = ransac.ransac(source, target, corres, distance=0.05, seed=0,
                             rules=dataclasses.replace(rules, exit_from="fitness"))
  np.testing.assert_allclose(ours.transform, np.eye(4), atol=1e-4)  # T_A, stopped early
  assert ours.search["num_samples"] < 20 and ours.fitness < 0.2  # ~90 of 700
  np.testing.assert_allclose(by_fitness.transform[:3, :3], rotation_b, atol=1e-4)  # ran on
  o3d.utility.random.seed(0)
  cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
  theirs = reg.registration_ransac_based_on_correspondence(
      source=cloud(source), target=cloud(target), corres=o3d.utility.Vector2iVector(corres),
      max_correspondence_distance=0.05,
      estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=False), ransac_n=3,
      checkers=[reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(0.05)],
      criteria=reg.RANSACConvergenceCriteria(max_iteration=100_000, confidence=0.9999))
  # The installed open3d stops on T_A too: its exit reads the inlier ratio, as CURRENT does.
  np.testing.assert_allclose(np.asarray(theirs.transformation), np.eye(4), atol=1e-4)
  assert theirs.fitness == pytest.approx(ours.fitness, abs=1e-3)


def test_nan_keypoints_are_refused_not_answered_with_the_identity():
  """ransac.ransac and alignment.ransac_on_correspondences returned the identity for NaN
  keypoints, as if the data had no consensus."""
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top
  source, target, corres, _ = _scene()
  bad = source.copy()
  bad[3] = np.nan
  with pytest.raises(ValueError, match="1 of 120 source rows are not finite"):
    ransac.ransac(bad, target, corres, distance=0.05)
  with pytest.raises(ValueError, match="not finite"):
    ransac.ransac(source, target, corres, distance=0.05, target_keypoints=np.full((4, 3), np.inf))
  with pytest.raises(ValueError, match="not finite"):
    alignment.ransac_on_correspondences(bad, target, corres, distance_threshold=0.05)
  with pytest.raises(ValueError, match="not finite"):  # even below RANSAC's 3 matches
    alignment.ransac_on_correspondences(bad, target, corres[:2], distance_threshold=0.05)


def test_the_runner_up_is_the_best_hypothesis_far_from_the_winner():
  """Group A (20 correspondences) on the identity, group B (12) a turn of 1 rad: the winner is
  T_A, the runner-up T_B with B's support; without group B it is only weak."""
  c, s = math.cos(1.0), math.sin(1.0)
  rotation_b = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
  source, target, corres, _ = _consensus_groups(1, 20, 12, 0, rotation_b, np.array([1.0, 0, 0]))
  rules = ransac.RansacRules(scoring="correspondences", checkers=False, max_iteration=2000)
  found = ransac.ransac(source, target, corres, distance=0.05, seed=0, rules=rules)
  np.testing.assert_allclose(found.transform, np.eye(4), atol=1e-4)
  search = found.search
  assert search["winner_support"] == pytest.approx(20 / 32)
  assert search["runner_up_support"] == pytest.approx(12 / 32)
  np.testing.assert_allclose(search["runner_up"][:3, :3], rotation_b, atol=1e-4)
  alone = ransac.ransac(source[:20], target[:20], corres[:20], distance=0.05, seed=0, rules=rules)
  assert alone.search["runner_up_support"] < 0.5 * alone.search["winner_support"]
