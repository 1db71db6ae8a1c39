"""The shipped verdict means the same at 250, 500 and 1,000 keypoints.

Judged on the nested benchmark's committed rows (benchmarks/evaluation/six_scenes/*.json.gz: every
3DMatch and 3DLoMatch pair of each finished scene, three runs, each count a prefix of one
description), labelled as fit_verdict.py labels them (RRE < 15 deg and RTE < 30 cm of the refined
transform `register` returns). On the scenes the model was fitted on (`fitted_on.scenes` in
verdict_model.json) this is not the held-out figure (docs/registration.md has that); it checks that
the package's model does not drift with the count, as the model fitted at 250 keypoints alone did
(recall 0.92 at 250, 0.79 at 500 and 0.66 at 1,000 on the same rows: correct results at
`register`'s default count read likely wrong). On the committed scenes it was not fitted on, the
same drift bounds hold; their level (below the fitted scenes', studyroom's most) is measured in
docs/registration.md.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from helpers import load_file

from spinnet_jax.registration import verdict

REPO = pathlib.Path(__file__).resolve().parents[2]
ROWS = REPO / "benchmarks" / "evaluation" / "six_scenes"


def _load_samples() -> list[dict]:
  fit_verdict = load_file(REPO / "benchmarks" / "registration" / "fit_verdict.py")
  return fit_verdict.load_samples([str(ROWS / "*.json.gz")])


@pytest.fixture(scope="module")
def samples():
  if not list(ROWS.glob("*.json.gz")):
    pytest.skip(f"no committed benchmark rows in {ROWS}")
  return _load_samples()


def _figures_by_count(samples: list[dict]) -> dict:
  """{count: (precision, recall)} of "likely correct" at the model's threshold."""
  threshold = verdict.likely_correct_threshold()
  figures = {}
  for count in (250, 500, 1000):
    chosen = [s for s in samples if s["keypoints"] == count]
    assert len(chosen) > 1000, (count, len(chosen))
    correct = np.array([s["correct"] for s in chosen])
    trusted = np.array([verdict.probability(s) for s in chosen]) >= threshold
    precision = (correct & trusted).sum() / trusted.sum()
    recall = (correct & trusted).sum() / correct.sum()
    figures[count] = (round(float(precision), 3), round(float(recall), 3))
  return figures


def _assert_no_drift(figures: dict) -> None:
  precisions, recalls = zip(*figures.values())
  assert max(precisions) - min(precisions) <= 0.03, figures
  assert max(recalls) - min(recalls) <= 0.05, figures


def _fitted_scenes() -> set[str]:
  return set(verdict.fitted_model()["fitted_on"]["scenes"])


def test_precision_and_recall_hold_at_each_count(samples):
  fitted = [s for s in samples if s["scene"] in _fitted_scenes()]
  figures = _figures_by_count(fitted)
  assert all(p >= 0.93 and r >= 0.90 for p, r in figures.values()), figures
  _assert_no_drift(figures)


def test_scenes_it_was_not_fitted_on_read_the_same_at_each_count(samples):
  held_out = [s for s in samples if s["scene"] not in _fitted_scenes()]
  if not held_out:
    pytest.skip("every committed scene's rows were fitted on")
  _assert_no_drift(_figures_by_count(held_out))
