"""SIGKILLs the smoke training after its first checkpoint, reruns the same command, and checks it.

Prints the step the rerun resumed from, its final step, and (with --compare, a workdir of an
uninterrupted smoke run) the largest parameter difference between the two final checkpoints.

Run:  python benchmarks/training/smoke_kill_resume.py --workdir /tmp/smoke_killed \\
          [--compare /tmp/smoke_heldout/run]
"""

from __future__ import annotations

import argparse
import pathlib
import re
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--workdir", type=pathlib.Path, required=True)
  parser.add_argument("--compare", type=pathlib.Path)
  args = parser.parse_args()
  sys.path.insert(0, str(ROOT))
  from spinnet_jax.descriptor import (  # pylint: disable=g-import-not-at-top
      checkpoints, model as model_lib)

  command = [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs/smoke.py"),
             "--workdir", str(args.workdir)]
  first = subprocess.Popen(command, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
  checkpoint_dir = args.workdir / checkpoints.CHECKPOINT_SUBDIR
  while first.poll() is None and not checkpoints_exist(checkpoint_dir):
    time.sleep(1)
  first.send_signal(signal.SIGKILL)
  first.wait()
  killed_at = sorted(int(p.name) for p in checkpoint_dir.iterdir() if p.name.isdigit())
  print(f"killed with SIGKILL; checkpoints on disk: {killed_at}")
  second = subprocess.run(command, capture_output=True, text=True, check=True)
  resumed = re.search(r"Resuming from step (\d+) of (\d+)", second.stderr)
  final = max(int(p.name) for p in checkpoint_dir.iterdir() if p.name.isdigit())
  print(f"rerun: {resumed.group(0) if resumed else 'did NOT resume'}; final step {final}")
  if args.compare:
    import jax  # pylint: disable=g-import-not-at-top
    import numpy as np  # pylint: disable=g-import-not-at-top
    ours = checkpoints.network_variables(
        model_lib.restore_model(checkpoint_dir / str(final)).network)
    theirs = checkpoints.network_variables(model_lib.restore_model(
        args.compare / checkpoints.CHECKPOINT_SUBDIR / str(final)).network)
    diffs = jax.tree.leaves(jax.tree.map(lambda a, b: float(np.max(np.abs(
        np.asarray(a) - np.asarray(b)))), ours, theirs))
    print(f"max |parameter difference| against {args.compare} at step {final}: {max(diffs):.3g}")


def checkpoints_exist(checkpoint_dir: pathlib.Path) -> bool:
  """True once a finished step folder exists (Orbax writes to a temporary name, then renames)."""
  return checkpoint_dir.is_dir() and any(p.name.isdigit() for p in checkpoint_dir.iterdir())


if __name__ == "__main__":
  main()
