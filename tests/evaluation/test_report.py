"""The side-by-side table: labels, the cache note, the std row rule and the expected figures."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax.evaluation import report


# The identities evaluate.py gives the released 3DMatch weights and FPFH at 0.3 m.
_RELEASED = "spinnet:official 3DMatch_best.pkl (3dmatch preset)|3dmatch|56e16bc4175aec0f|float32"
_IDENTITY = {"spinnet": _RELEASED, "fpfh": "fpfh:r=0.3"}


def _result(name, label, fmr, scenes=("room_0_0", "room_0_1"), cached=0, **protocol):
  summary = {"pairs": 3, "FMR": fmr, "IR": 0.2, "RR": 0.5}
  return {
      "protocol": {"dataset": "synthetic", "num_keypoints": 250, "register": True,
                   "ransac_iterations": 50_000, "scenes": list(scenes), "tau_1": 0.1,
                   "tau_2": 0.05, "rmse_threshold": 0.2, "success_criterion": "rmse",
                   "keypoint_source": "random draw", "descriptor": _IDENTITY[name], "seed": 0,
                   "descriptor_label": label, **protocol},
      "scenes": {s: dict(summary) for s in scenes}, "mean": {"FMR": fmr, "IR": 0.2, "RR": 0.5},
      "std": {"FMR": 0.0, "IR": 0.0, "RR": 0.0},
      "timing": {"describe_s": 1.5, "cached_fragments": cached, "fragments": 6}}


def test_side_by_side_with_cache_note_and_legend(monkeypatch):
  monkeypatch.setattr(report, "SYNTHETIC_EXPECTED", {"spinnet": {"FMR": (90.0, 100.0)}})
  monkeypatch.setattr(report, "SYNTHETIC_EXPECTED_SEEDS", (0, 1))
  table = report.format_table([_result("spinnet", "SpinNet (3dmatch)", 1.0, cached=6),
                               _result("fpfh", "FPFH (r = 0.3 m)", 0.25)])
  lines = table.splitlines()
  assert "SpinNet (3dmatch)" in lines[0] and "FPFH (r = 0.3 m)" in lines[0]
  assert lines[1].count("FMR %") == 2
  assert lines[3].split()[:4] == ["room_0_0", "3", "100.0", "20.0"]
  assert lines[3].split()[5] == "25.0"  # FPFH's FMR beside SpinNet's
  assert "56e16bc4175aec0f" not in table  # the cache key stays in the JSON
  assert "SpinNet (3dmatch): all 6 fragments from the descriptor cache" in table
  assert "FPFH (r = 0.3 m): 6 fragments described in 1.5 s" in table
  assert not any(line.startswith("std") for line in lines)  # two scenes
  assert ("Expected for SpinNet (3dmatch) here (measured at seeds 0 and 1, "
          f"{report.SYNTHETIC_EXPECTED_THREADS}): FMR 90-100 %") in table
  assert "Expected for FPFH" not in table  # no measured range for it


@pytest.mark.parametrize("change", [{"num_keypoints": 40}, {"scenes": ["room_0_0"]},
                                    {"keypoint_source": "--keypoints fps:250 per fragment"},
                                    {"dataset": "3dmatch"}, {"seed": 7},  # seeds 0-4 were measured
                                    {"descriptor": "spinnet:runs/smoke|3dmatch|0123456789abcdef|"
                                                   "float32"},
                                    {"descriptor": "spinnet:3DMatch_best.pkl|3dmatch"}])
def test_expected_figures_only_for_the_full_default_run(monkeypatch, change):
  monkeypatch.setattr(report, "SYNTHETIC_EXPECTED", {"spinnet": {"FMR": (90.0, 100.0)}})
  result = _result("spinnet", "SpinNet", 1.0, **change)
  if "scenes" in change:
    result["scenes"] = {"room_0_0": result["scenes"]["room_0_0"]}
  assert "Expected" not in report.format_table(result)


def test_std_row_from_three_scenes():
  table = report.format_table(_result("spinnet", "SpinNet", 1.0, scenes=("a", "b", "c")))
  assert any(line.startswith("std") for line in table.splitlines())


def test_a_scene_without_an_ir_shows_a_dash_and_the_mean_says_over_which_scenes():
  result = _result("fpfh", "FPFH", 0.25, scenes=("a", "b", "c"))
  del result["scenes"]["c"]["IR"]  # no matched pair there under the published rule
  result["mean_scenes"] = {"FMR": 3, "IR": 2, "RR": 3}
  table = report.format_table(result)
  row_c = next(line for line in table.splitlines() if line.startswith("c "))
  assert row_c.split()[3] == "-" and "nan" not in table.lower()
  assert "FPFH: IR mean over the 2 of 3 scenes that have one" in table


def _run(ratios, registered, precision=None, **protocol):
  """A result of three pairs with these inlier ratios (FMR at tau_2 = 0.05) and RR verdicts."""
  pairs = [{"scene": "s", "source": str(i), "target": str(i + 1), "inlier_ratio": r,
            "matched": r > 0.05, "registered": g, "eligible": True}
           for i, (r, g) in enumerate(zip(ratios, registered))]
  summary = {"FMR": sum(p["matched"] for p in pairs) / 3, "IR": sum(ratios) / 3,
             "RR": sum(registered) / 3}
  result = _result("spinnet", f"SpinNet{'' if precision is None else ', ' + precision}",
                   summary["FMR"], **protocol)
  if precision is not None:
    result["protocol"]["precision"] = precision
  result.update(pairs=pairs, overall=summary, mean=dict(summary))
  return result


def test_two_runs_compare_pair_by_pair():
  full = _run([0.20, 0.06, 0.01], [True, True, False], "float32")
  half = _run([0.21, 0.04, 0.01], [True, False, False], "bfloat16")
  comparison = report.compare_pairs(full, half)
  np.testing.assert_allclose(comparison["ir_differences"], [0.01, -0.02, 0.0], atol=1e-12)
  assert [c["pair"] for c in comparison["fmr_changed"]] == ["s/1-2"]
  assert comparison["fmr_changed"][0]["matched"] == (True, False)
  assert [c["pair"] for c in comparison["rr_changed"]] == ["s/1-2"]
  assert comparison["metrics"]["FMR (all pairs)"] == pytest.approx((2 / 3, 1 / 3))
  assert comparison["protocol_differences"] == []  # descriptor and precision are what differs
  text = report.format_comparison(comparison)
  assert "FMR (all pairs) %" in text and "-33.33" in text
  assert "Pairs whose FMR verdict (IR > tau_2) changed: 1 of 3: s/1-2 (IR 6.00 -> 4.00 %)" in text
  assert "largest 2.000 (s/1-2)" in text and "unchanged on 1 of 3 pairs" in text
  other = report.compare_pairs(full, _run([0.2, 0.06, 0.01], [True] * 3, num_keypoints=40))
  assert other["protocol_differences"] == ["num_keypoints"]
  assert "the protocols also differ in num_keypoints" in report.format_comparison(other)


def test_runs_on_other_pairs_are_not_compared():
  shorter = _run([0.2, 0.06, 0.01], [True] * 3)
  shorter["pairs"] = shorter["pairs"][:2]
  with pytest.raises(ValueError, match="not on the same pairs"):
    report.compare_pairs(_run([0.2, 0.06, 0.01], [True] * 3), shorter)


def test_table_names_the_precision_and_keeps_float32_ranges_to_float32(monkeypatch):
  monkeypatch.setattr(report, "SYNTHETIC_EXPECTED", {"spinnet": {"FMR": (90.0, 100.0)}})
  half = _result("spinnet", "SpinNet (3dmatch, bfloat16)", 1.0, precision="bfloat16")
  table = report.format_table(half)
  assert "6 fragments described in 1.5 s (bfloat16 network)" in table
  assert "Expected" not in table, "the ranges were measured in float32"
  assert "Expected" in report.format_table(_result("spinnet", "SpinNet", 1.0,
                                                   precision="float32"))
