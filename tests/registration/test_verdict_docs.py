"""The verdict's precision and recall as the README states them are the held-out figures that
docs/registration.md measured for the model the package ships (one figure everywhere)."""

from __future__ import annotations

import json
import pathlib
import re

REPO = pathlib.Path(__file__).resolve().parents[2]


def _held_out_row() -> dict:
  """docs/registration.md's leave-one-scene-out row over all judgements."""
  text = (REPO / "docs" / "registration.md").read_text()
  found = re.search(r"^\| all \| (\d+) \| (\d+) \| ([0-9.]+) \| ([0-9.]+) \|", text, re.M)
  assert found, "docs/registration.md has no '| all | judged | correct | ...' row"
  judged, correct, precision, recall = found.groups()
  return {"judged": int(judged), "correct": int(correct), "precision": float(precision),
          "recall": float(recall)}


def test_the_docs_row_is_the_shipped_models_data():
  model = json.loads((REPO / "spinnet_jax" / "registration" / "verdict_model.json").read_text())
  row = _held_out_row()
  assert (row["judged"], row["correct"]) == (model["fitted_on"]["samples"],
                                             model["fitted_on"]["correct"])
  held_out = model["fitted_on"].get("held_out")
  if held_out:  # models fitted since fit_verdict.py stores them
    assert (row["precision"], row["recall"]) == (held_out["precision"], held_out["recall"])


def test_every_readme_mention_of_the_verdict_gives_the_docs_figures():
  text = re.sub(r"\s+", " ", (REPO / "README.md").read_text())
  mentions = re.findall(r"precision (0\.\d+)(?:,| and) recall (0\.\d+)", text)
  assert len(mentions) >= 2, mentions  # the registration paragraph and the benchmark table
  row = _held_out_row()
  for precision, recall in mentions:
    assert (float(precision), float(recall)) == (round(row["precision"], 2),
                                                 round(row["recall"], 2)), mentions
