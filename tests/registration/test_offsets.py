"""Registration at georeferenced coordinates: the same pair 4e6 m from the origin registers, and
is judged, as at the origin (RANSAC, SC2, ICP and the verdict work on centred coordinates)."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax.evaluation import runner
from spinnet_jax.registration import metrics, pipeline, ransac
from spinnet_jax.descriptor import presets
from spinnet_jax import keypoints as keypoints_lib

OFFSET = np.array([4e6, 2e6, 0.0])  # UTM-like easting, northing


def _shifted(transform, offset):
  """The same motion between both clouds moved by `offset`: shift(o) T shift(-o)."""
  out = np.array(transform, np.float64)
  out[:3, 3] = transform[:3, 3] + offset - transform[:3, :3] @ offset
  return out


@pytest.fixture(scope="module")
def pair():
  """A synthetic room pair with exact ground truth, keypoints and descriptors that match 40 %."""
  dataset = runner.make_dataset("synthetic", seed=0)
  p = dataset.pairs[0]
  source, target = dataset.load_points(p.source_key), dataset.load_points(p.target_key)
  rng = np.random.default_rng(0)
  kp_s = source[rng.choice(len(source), 250, replace=False)]
  kp_t = target[rng.choice(len(target), 250, replace=False)]
  matched = rng.random(250) < 0.4
  kp_t[matched] = metrics.transform_points(p.transform, kp_s[matched]) + rng.normal(
      0, 0.005, (matched.sum(), 3))
  d_s = rng.normal(size=(250, 32))
  d_t = rng.normal(size=(250, 32))
  d_t[matched] = d_s[matched] + rng.normal(0, 0.01, (matched.sum(), 32))
  return source, target, kp_s, kp_t, d_s, d_t, p.transform


def _described(points, keypoints, descriptors, offset):
  points, keypoints = points + offset, keypoints + offset
  down = keypoints_lib.sample_keypoints(points, len(points), "voxel", voxel_size=0.025)
  return pipeline.DescribedCloud(points, keypoints, descriptors, down, 0.0)


@pytest.mark.parametrize("estimator", pipeline.ESTIMATORS)
def test_register_at_a_utm_offset_matches_the_origin_run(pair, estimator):
  source, target, kp_s, kp_t, d_s, d_t, truth = pair
  runs = {}
  # Each fragment's sensor moves with it (at the origin of its own frame before the offset).
  for name, offset, sensors in (("origin", np.zeros(3), (None, None)),
                                ("utm", OFFSET, (OFFSET, OFFSET)), ("utm, no sensors", OFFSET,
                                                                    (None, None))):
    runs[name] = pipeline._align(  # pylint: disable=protected-access
        _described(source, kp_s, d_s, offset), _described(target, kp_t, d_t, offset),
        preset=presets.get_preset("3dmatch"), seed=0, icp=True, ransac_iterations=50_000,
        estimator=estimator, sensors=sensors)
  origin, utm = runs["origin"], runs["utm"]
  # With the sensors at the origin, clouds 4e6 m away cannot be in their sensors' frames: no
  # free-space share; everything else is the same.
  assert "free_space_share" in origin.verdict.figures
  assert runs["utm, no sensors"].verdict.figures.keys() == (
      origin.verdict.figures.keys() - {"free_space_share"})
  rte_origin = metrics.translation_error(origin.transform, truth)
  # The far result taken back to the origin's frame (float64: exact to ~1e-9 m at 4e6 m); in
  # the far frame itself any rotation error times the 4e6 m lever shows in the translation.
  back = _shifted(utm.transform, -OFFSET)
  rte_utm = metrics.translation_error(back, truth)
  assert rte_origin < 0.05, rte_origin
  assert abs(rte_utm - rte_origin) < 1e-3, (rte_utm, rte_origin)
  assert metrics.rotation_error_deg(back, origin.transform) < 0.2
  assert utm.verdict.likely_correct == origin.verdict.likely_correct
  assert utm.verdict.probability == pytest.approx(origin.verdict.probability, abs=1e-6)
  assert utm.verdict.figures.keys() == origin.verdict.figures.keys()
  for key, value in origin.verdict.figures.items():
    if isinstance(value, (str, bool)):  # the estimator's name, whether a runner-up was found
      assert utm.verdict.figures[key] == value, key
    else:
      assert utm.verdict.figures[key] == pytest.approx(value, rel=1e-4, abs=1e-4), key
  # The keypoints come back in the user's frame.
  np.testing.assert_array_equal(utm.source_keypoints, kp_s + OFFSET)


def test_ransac_at_a_utm_offset(pair):
  _, _, kp_s, kp_t, d_s, d_t, truth = pair
  matches = metrics.mutual_nearest_neighbours(d_s, d_t)
  origin = ransac.ransac(kp_s, kp_t, matches, distance=0.05, seed=3)
  far = ransac.ransac(kp_s + OFFSET, kp_t + OFFSET, matches, distance=0.05, seed=3)
  assert metrics.translation_error(origin.transform, truth) < 0.05
  back = _shifted(far.transform, -OFFSET)
  assert metrics.translation_error(back, origin.transform) < 1e-3
  assert far.search["hypothesis"] == origin.search["hypothesis"] and far.fitness == origin.fitness


def test_the_verdicts_refinement_fixes_a_near_estimate_at_any_offset(pair):
  """`refinement.refine` (what the verdict's label is about, as `register` returns it) takes an
  estimate 4 deg and 12 cm off to within a degree and 5 cm of the truth, at the origin
  and 4e6 m away alike."""
  from spinnet_jax.registration import refinement  # pylint: disable=g-import-not-at-top
  source, target, _, _, _, _, truth = pair
  preset = presets.get_preset("3dmatch")
  angle = np.deg2rad(4.0)
  nudge = np.eye(4)
  nudge[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                   [0, 0, 1]]
  centre = target.mean(axis=0)  # turned about the target's middle, then shifted 12 cm
  nudge[:3, 3] = centre - nudge[:3, :3] @ centre + [0.12, 0.0, 0.0]
  rough = nudge @ truth
  assert metrics.rotation_error_deg(rough, truth) > 3.9
  results = {}
  for name, offset in (("origin", np.zeros(3)), ("utm", OFFSET)):
    down = [keypoints_lib.voxel_downsample(c + offset, 0.025) for c in (source, target)]
    refined = refinement.refine(down[0], down[1], _shifted(rough, offset), preset)
    results[name] = _shifted(refined, -offset)
  for refined in results.values():
    assert metrics.rotation_error_deg(refined, truth) < 1.0
    assert metrics.translation_error(refined, truth) < 0.05
  assert metrics.translation_error(results["utm"], results["origin"]) < 1e-3


def test_free_space_off_judges_by_the_first_stage_alone(pair):
  """`free_space=False` (clouds not in their sensors' frames): the verdict reads no share, and
  its probability is the first stage's, not the stage's re-reading of a share from nowhere."""
  from spinnet_jax.registration import verdict  # pylint: disable=g-import-not-at-top
  source, target, kp_s, kp_t, d_s, d_t, _ = pair
  model = verdict.fitted_model()
  assert "free_space" in model  # the shipped model has the stage, so the switch matters
  runs = {on: pipeline._align(  # pylint: disable=protected-access
      _described(source, kp_s, d_s, np.zeros(3)), _described(target, kp_t, d_t, np.zeros(3)),
      preset=presets.get_preset("3dmatch"), seed=0, icp=True, ransac_iterations=50_000,
      estimator="sc2", free_space=on) for on in (True, False)}
  on, off = runs[True], runs[False]
  np.testing.assert_array_equal(on.transform, off.transform)
  assert off.verdict.figures.keys() == on.verdict.figures.keys() - {"free_space_share"}
  first = 1.0 / (1.0 + np.exp(-verdict.first_stage_log_odds(off.verdict.figures, model)))
  assert off.verdict.probability == pytest.approx(first, abs=1e-12)
  # With the share, the stage re-reads it (this pair's first stage is above its from_probability).
  assert first >= model["free_space"]["from_probability"]
  assert on.verdict.probability == pytest.approx(verdict.probability(on.verdict.figures, model))
  # A share from a sensor that is not there can turn the verdict: the same figures with the
  # whole cloud "in free space" read likely wrong.
  moved = dict(off.verdict.figures, free_space_share=1.0)
  assert verdict.probability(moved, model) < verdict.likely_correct_threshold() < first
