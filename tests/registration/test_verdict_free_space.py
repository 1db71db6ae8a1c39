"""The verdict's free-space stage: how it reads a share, how fit_verdict.py holds scenes out, and
that shares measured on other rows are refused.

The stage is not in the shipped model yet (issue 33: it ships with the six-scene refit); these
tests hold the mechanics on synthetic registrations and on the committed rows.
"""

from __future__ import annotations

import gzip
import json
import pathlib

import numpy as np
import pytest
from helpers import load_file

from spinnet_jax.registration import verdict

REPO = pathlib.Path(__file__).resolve().parents[2]
ROWS = REPO / "benchmarks" / "evaluation" / "six_scenes"
FEATURES = ("inlier_ratio", "fitness")


@pytest.fixture(scope="module")
def fit_verdict():
  return load_file(REPO / "benchmarks" / "registration" / "fit_verdict.py")


def _model(stage: dict | None = None) -> dict:
  model = {"features": list(FEATURES), "mean": [0.1, 0.4], "scale": [0.1, 0.2],
           "weights": [2.0, 1.0], "bias": 0.5}
  return model if stage is None else {**model, "free_space": stage}


_STAGE = {"features": ["log_odds", "free_space_share", "sqrt_free_space_share"],
          "from_probability": 0.4, "mean": [0.0, 0.0, 0.0], "scale": [1.0, 1.0, 1.0],
          "weights": [1.0, -10.0, -5.0], "bias": 1.0}


def test_the_stage_reads_a_share_only_where_there_is_one_and_the_first_stage_trusts():
  trusted = {"inlier_ratio": 0.3, "fitness": 0.6}  # first stage: z = 4 + 1 + 0.5
  doubted = {"inlier_ratio": 0.0, "fitness": 0.1}  # z = -2 - 1.5 + 0.5: p = 0.047
  alone = verdict.probability(trusted, _model())
  assert alone == pytest.approx(1 / (1 + np.exp(-5.5)))
  # No share (clouds not in their sensors' frames): the first stage's probability stands.
  assert verdict.probability(trusted, _model(_STAGE)) == alone
  assert verdict.probability({**trusted, "free_space_share": None}, _model(_STAGE)) == alone
  # A share: z2 = 5.5 - 10 s - 5 sqrt(s) + 1.
  for share in (0.0, 0.05, 0.3):
    z2 = 5.5 - 10 * share - 5 * np.sqrt(share) + 1.0
    assert verdict.probability({**trusted, "free_space_share": share}, _model(_STAGE)) == (
        pytest.approx(1 / (1 + np.exp(-z2))))
  assert verdict.probability({**trusted, "free_space_share": 0.5}, _model(_STAGE)) < 0.5
  # Below from_probability the first stage's call stands, whatever the share.
  low = verdict.probability(doubted, _model())
  assert low < 0.4
  assert verdict.probability({**doubted, "free_space_share": 0.0}, _model(_STAGE)) == low


def test_the_stage_learns_that_free_space_means_wrong():
  rng = np.random.default_rng(0)
  n = 2000
  correct = rng.random(n) < 0.7
  shares = np.where(correct, rng.uniform(0, 0.08, n), rng.uniform(0.05, 0.5, n))
  log_odds = rng.normal(2.0, 1.0, n)  # the first stage cannot tell them apart
  stage = verdict.fit_free_space_stage(log_odds, shares, correct, from_probability=0.4)
  assert stage["from_probability"] == 0.4 and stage["features"] == list(verdict.FREE_SPACE_FEATURES)
  model = _model(stage)
  figures = {"inlier_ratio": 0.3, "fitness": 0.6}
  clean = verdict.probability({**figures, "free_space_share": 0.01}, model)
  through = verdict.probability({**figures, "free_space_share": 0.3}, model)
  assert clean > 0.9 and through < 0.1, (clean, through)
  with pytest.raises(ValueError, match="no registration at or above probability 0.99"):
    verdict.fit_free_space_stage(np.full(3, -5.0), np.zeros(3), np.ones(3),
                                 from_probability=0.99)


def _synthetic_samples(rng: np.random.Generator) -> list[dict]:
  samples = []
  for scene in ("a", "b", "c", "d"):
    for _ in range(300):
      correct = bool(rng.random() < 0.6)
      samples.append({"scene": scene, "correct": correct,
                      "inlier_ratio": rng.normal(0.2 if correct else 0.1, 0.08),
                      "fitness": rng.normal(0.5, 0.2),
                      "free_space_share": (rng.uniform(0, 0.08) if correct else
                                           rng.uniform(0.02, 0.4))})
  return samples


def test_a_held_out_scene_never_reaches_its_own_model(fit_verdict):
  """Changing one scene's labels changes no probability of that scene: its first stage is fitted
  without it, its free-space stage on the other scenes through first stages that saw neither."""
  samples = _synthetic_samples(np.random.default_rng(1))
  first_z, both = fit_verdict.free_space_held_out(samples, 1.0, FEATURES, 0.4)
  flipped = [{**s, "correct": not s["correct"]} if s["scene"] == "b" else s for s in samples]
  first_z2, both2 = fit_verdict.free_space_held_out(flipped, 1.0, FEATURES, 0.4)
  own = np.array([s["scene"] == "b" for s in samples])
  np.testing.assert_array_equal(first_z2[own], first_z[own])
  np.testing.assert_array_equal(both2[own], both[own])
  assert np.abs(both2[~own] - both[~own]).max() > 1e-3  # the others did learn from b
  # The stage helps where the share carries what the first stage misses.
  y = np.array([s["correct"] for s in samples])
  first = 1 / (1 + np.exp(-first_z))
  assert np.mean((both >= 0.5) == y) > np.mean((first >= 0.5) == y) + 0.05
  with pytest.raises(SystemExit, match="needs three scenes"):
    fit_verdict.free_space_held_out([s for s in samples if s["scene"] in "ab"], 1.0, FEATURES,
                                    0.4)


def test_shares_of_other_rows_are_refused(fit_verdict, tmp_path):
  rows = sorted(ROWS.glob("sun3d-mit*.json.gz"))
  if not rows:
    pytest.skip(f"no committed studyroom rows in {ROWS}")
  data = json.loads(gzip.decompress(rows[0].read_bytes()))
  key = "3dmatch/default:sc2/250"
  count = len(data["runs"][key]["rows"])
  shares = {"runs": {key: [0.01] * count}, "fingerprints": {key: "0" * 16}}
  (tmp_path / f"{data['scene']}.json.gz").write_bytes(gzip.compress(json.dumps(shares).encode()))
  with pytest.raises(SystemExit, match="measured on other rows than the committed ones"):
    fit_verdict.load_samples([str(rows[0])], free_space=tmp_path)
  # The right fingerprint: every registered row of that run carries its share, no other run does.
  free_space_rows = load_file(REPO / "benchmarks" / "registration" / "free_space_rows.py")
  six_scenes = load_file(REPO / "benchmarks" / "evaluation" / "six_scenes.py")
  shares["fingerprints"][key] = free_space_rows.fingerprint(six_scenes.expand(data["runs"][key]))
  (tmp_path / f"{data['scene']}.json.gz").write_bytes(gzip.compress(json.dumps(shares).encode()))
  samples = fit_verdict.load_samples([str(rows[0])], free_space=tmp_path)
  with_share = [s for s in samples if "free_space_share" in s]
  assert with_share and all((s["benchmark"], s["run"], s["keypoints"]) ==
                            ("3dmatch", "default:sc2", 250) for s in with_share)
  assert all(s["free_space_share"] == 0.01 for s in with_share)


def test_the_every_cell_rule_raises_the_threshold_until_the_weakest_cell_holds(fit_verdict):
  # Two cells of 100 registrations each. In cell A everything said from 0.5 is right; in cell B
  # the wrong ones reach 0.7, so over all 0.95 holds from 0.5 but B alone needs 0.71.
  samples, y, p = [], [], []
  for _ in range(100):
    samples.append({"keypoints": 250, "run": "default:sc2"})
    y.append(1.0)
    p.append(0.9)
  for i in range(100):
    samples.append({"keypoints": 250, "run": "default:ransac"})
    wrong = i < 10
    y.append(0.0 if wrong else 1.0)
    p.append(0.7 if wrong else 0.9)
  y, p = np.array(y), np.array(p)
  assert fit_verdict.choose_threshold(y, p, 0.95) == 0.5
  assert fit_verdict.choose_threshold_every_cell(samples, y, p, 0.95) == 0.71
  # A cell that never reaches the precision: the threshold whose weakest cell is best.
  p_b = np.where(np.arange(200) >= 100, 0.9, p)
  y_b = np.where((np.arange(200) >= 100) & (np.arange(200) < 110), 0.0, y)
  assert fit_verdict.choose_threshold_every_cell(samples, y_b, p_b, 0.95) == 0.5
