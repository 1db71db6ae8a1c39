"""The shipped verdict means the same at 250, 500 and 1,000 keypoints.

Judged on the nested benchmark's committed rows (benchmarks/evaluation/six_scenes/*.json.gz: every
3DMatch and 3DLoMatch pair of the six staged scenes, three runs, each count a prefix of one
description), each row with its free-space share, labelled as fit_verdict.py labels them (RRE <
15 deg and RTE < 30 cm of the refined transform `register` returns). The shipped model was fitted
on all six scenes, so the first test is in sample (0.965 / 0.936, 0.969 / 0.940 and 0.969 / 0.952
at 250, 500 and 1,000); it checks that the package's model does not drift with the count, as the
model fitted at 250 keypoints alone did (recall 0.92 at 250, 0.79 at 500 and 0.66 at 1,000 on two
of these scenes: correct results at `register`'s default count read likely wrong). The second
recomputes the leave-one-scene-out figures the model stores (`fitted_on.held_out`, the figures
docs/registration.md and the README give) from the committed rows, and checks them for drift too.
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
  return fit_verdict.load_samples([str(ROWS / "*.json.gz")], free_space=fit_verdict.FREE_SPACE)


@pytest.fixture(scope="module")
def samples():
  if not list(ROWS.glob("*.json.gz")):
    pytest.skip(f"no committed benchmark rows in {ROWS}")
  return _load_samples()


def _figures_by_count(samples: list[dict], probabilities=None) -> dict:
  """{count: (precision, recall)} of "likely correct" at the model's threshold."""
  threshold = verdict.likely_correct_threshold()
  if probabilities is None:
    probabilities = [verdict.probability(s) for s in samples]
  figures = {}
  for count in (250, 500, 1000):
    chosen = [n for n, s in enumerate(samples) if s["keypoints"] == count]
    assert len(chosen) > 1000, (count, len(chosen))
    correct = np.array([samples[n]["correct"] for n in chosen])
    trusted = np.array([probabilities[n] for n in chosen]) >= threshold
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


def test_the_stored_held_out_figures_are_the_rows_leave_one_scene_out(samples):
  model = verdict.fitted_model()
  fitted_on = model["fitted_on"]
  assert sorted({s["scene"] for s in samples}) == fitted_on["scenes"]
  assert all(s.get(verdict.FREE_SPACE_FIGURE) is not None for s in samples)  # the stage reads all
  fit_verdict = load_file(REPO / "benchmarks" / "registration" / "fit_verdict.py")
  _, held_out = fit_verdict.free_space_held_out(samples, fitted_on["l2"], model["features"],
                                                model["free_space"]["from_probability"])
  figures = _figures_by_count(samples, held_out)
  stored = fitted_on["held_out"]["per_count"]
  assert figures == {count: (stored[str(count)]["precision"], stored[str(count)]["recall"])
                     for count in (250, 500, 1000)}, (figures, stored)
  assert all(p >= 0.95 and r >= 0.90 for p, r in figures.values()), figures
  _assert_no_drift(figures)
