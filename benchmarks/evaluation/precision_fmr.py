"""What bfloat16 costs on real pairs: two results JSON of evaluate.py, set side by side.

Reads a float32 and a bfloat16 run on the same pairs (as benchmarks/evaluation/shared_3dmatch.py
writes them: spinnet_3dmatch_<K>.json and spinnet_bf16_3dmatch_<K>.json) and prints FMR, IR and RR
of both, the per-pair inlier-ratio differences, and how many pairs changed their FMR (and
registration) verdict. Issue 10's rule for shipping bfloat16: at most one of the 62 pairs changes
its FMR verdict (and a mean golden cosine >= 0.999, benchmarks/descriptor/precision_cost.py).

Run:  python benchmarks/evaluation/precision_fmr.py /tmp/shared_3dmatch/spinnet_3dmatch_500.json \\
          /tmp/shared_3dmatch/spinnet_bf16_3dmatch_500.json [--top 10]
Works for any two runs on the same pairs (other weights, another protocol option).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def compare_files(reference: pathlib.Path, other: pathlib.Path, top: int = 5) -> str:
  """The comparison of two results files as text
  (`spinnet_jax.evaluation.report.format_comparison`)."""
  sys.path.insert(0, str(ROOT))
  from spinnet_jax.evaluation import report  # pylint: disable=g-import-not-at-top
  a, b = (json.loads(pathlib.Path(p).read_text()) for p in (reference, other))
  header = [f"first:  {reference} ({a['protocol'].get('precision', 'no precision recorded')})",
            f"second: {other} ({b['protocol'].get('precision', 'no precision recorded')})"]
  return "\n".join(header + [report.format_comparison(report.compare_pairs(a, b), top=top)])


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("reference", type=pathlib.Path, help="results JSON of the float32 run")
  parser.add_argument("other", type=pathlib.Path, help="results JSON of the bfloat16 run")
  parser.add_argument("--top", type=int, default=5, help="pairs listed by |IR difference|")
  args = parser.parse_args()
  print(compare_files(args.reference, args.other, args.top))


if __name__ == "__main__":
  main()
