"""`python -m spinnet_jax.selfcheck`: does this installation reproduce the published model?

Describes a few patches shipped inside the package (`selfcheck_data/`, cut from the reference
outputs of the official SpinNet code with the released weights; `selfcheck_data/README.md` says
which) with the released weights, found in $SPINNET_JAX_HOME or downloaded, and compares the
descriptors with the reference ones. Prints the figures and pass or fail per model; exit status 0
when every model passes, 1 when one fails, 2 when the weights cannot be had.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.resources
import sys
from typing import Optional, Sequence

import numpy as np

from spinnet_jax.errors import InputError

# The bounds tests/descriptor/test_parity.py asserts (cosine, and 1e-4 per entry for "within"). On
# one 2-core EPYC these patches came within 4.6e-6 (3dmatch) and 2.1e-6 (kitti) of the reference; on
# another (same jax, no AVX-512 either) 3dmatch patch 0 differed by 1.0e-3 and the rest by
# 3e-6: a point of that patch sits on a voxel boundary, and float32 rounding that differs between
# CPUs moves it across. So one patch of a model may differ by up to ROUNDING_OUTLIER; all the
# others must be within MAX_ABS_DIFFERENCE. One released weight moved by 0.01 puts three of the
# four 3dmatch patches beyond 1.6e-4 (tests/package/test_selfcheck.py): still a failure.
MIN_COSINE = 0.9999
MAX_ABS_DIFFERENCE = 1e-4
ROUNDING_OUTLIER = 5e-3
MODELS = ("3dmatch", "kitti")


@dataclasses.dataclass(frozen=True)
class CheckResult:
  """One model's comparison with the reference descriptors.

  `max_abs_difference` is over all patches; `rest_abs_difference` over all patches but the one
  that differs most (the one patch float rounding may move across a voxel boundary).
  """

  model: str
  source: str
  patches: int
  min_cosine: float
  max_abs_difference: float
  rest_abs_difference: Optional[float] = None

  @property
  def passed(self) -> bool:
    rest = self.max_abs_difference if self.rest_abs_difference is None else \
        self.rest_abs_difference
    return (self.min_cosine > MIN_COSINE and rest < MAX_ABS_DIFFERENCE and
            self.max_abs_difference < ROUNDING_OUTLIER)

  def line(self) -> str:
    verdict = "pass" if self.passed else "FAIL"
    rest = "" if self.rest_abs_difference is None else (
        f", the other patches {self.rest_abs_difference:.2e} (need < {MAX_ABS_DIFFERENCE:g}; "
        f"one patch may reach {ROUNDING_OUTLIER:g})")
    return (f"{self.model}: {verdict}: {self.patches} patches with {self.source}: min cosine "
            f"{self.min_cosine:.7f} (needs > {MIN_COSINE}), max |difference| "
            f"{self.max_abs_difference:.2e}{rest}")


def golden() -> dict:
  """The shipped reference arrays, {name: array} (`selfcheck_data/selfcheck_golden.npz`)."""
  path = importlib.resources.files("spinnet_jax") / "selfcheck_data" / "selfcheck_golden.npz"
  with importlib.resources.as_file(path) as file, np.load(file) as data:
    return {k: data[k] for k in data.files}


def check(name: str = "3dmatch", model=None, reference: Optional[dict] = None) -> CheckResult:
  """Describes the shipped patches of `name` ("3dmatch" or "kitti") and compares them.

  Args:
    name: which reference set (and, without `model`, which released weights).
    model: a loaded `SpinNetModel` to check instead of the released weights of `name`.
    reference: the golden arrays (default: the shipped ones).
  """
  from spinnet_jax import api  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
  reference = golden() if reference is None else reference
  if name not in MODELS:
    raise InputError(f"model {name!r}: the self-check has references for {', '.join(MODELS)}.")
  loaded = model_lib.load_pretrained(name) if model is None else model
  ours = np.asarray(api.describe_patches(reference[f"{name}_patches"], model=loaded,
                                                 normalize=False), np.float64)
  ref = reference[f"{name}_descriptor"].astype(np.float64)
  cosine = np.sum(ours * ref, 1) / np.maximum(
      np.linalg.norm(ours, axis=1) * np.linalg.norm(ref, axis=1), 1e-30)
  # NaN descriptors must fail, not compare as "not below the bound".
  min_cosine = float(np.nan_to_num(cosine, nan=-1.0).min())
  per_patch = np.sort(np.nan_to_num(np.abs(ours - ref), nan=np.inf).max(axis=1))
  rest = float(per_patch[-2]) if len(per_patch) > 1 else float(per_patch[-1])
  return CheckResult(name, loaded.source, len(ref), min_cosine, float(per_patch[-1]), rest)


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = argparse.ArgumentParser(
      prog="python -m spinnet_jax.selfcheck",
      description="Checks that this installation reproduces the published SpinNet model: a few "
                  "patches shipped with the package are described with the released weights "
                  "($SPINNET_JAX_HOME, else downloaded once) and compared with the official "
                  "code's descriptors. Exit status 0 pass, 1 fail, 2 weights unavailable.")
  parser.add_argument("--model", choices=MODELS + ("all",), default="all",
                      help="which released weights to check (default all)")
  args = parser.parse_args(argv)
  from spinnet_jax.weights import released  # pylint: disable=g-import-not-at-top
  from spinnet_jax.cli import common as cli  # pylint: disable=g-import-not-at-top
  cli.quiet_startup_noise()
  cli.plain_log_lines(False)
  names = MODELS if args.model == "all" else (args.model,)
  reference = golden()
  results = []
  for name in names:
    try:
      result = check(name, reference=reference)
    except (released.WeightsUnavailableError, FileNotFoundError) as e:
      print(f"selfcheck: error: {e}", file=sys.stderr)
      return 2
    print(result.line(), flush=True)
    results.append(result)
  ok = all(r.passed for r in results)
  print("self-check passed: this installation reproduces the published model's descriptors."
        if ok else "self-check FAILED: the descriptors differ from the published model's; "
        "reinstall, or report it with the lines above.")
  return 0 if ok else 1


if __name__ == "__main__":
  sys.exit(main())
