"""Every command parses and checks its arguments before it imports JAX or open3d (issue 34, 9):
a mistyped flag or --help costs a second, not the 12-22 s those imports take on a small machine.

Each command runs in a child process that reports, at exit, which of the heavy modules were
imported; no timing is asserted.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from spinnet_jax.cli import common
from helpers import REPO_ROOT as REPO

HEAVY = ("jax", "open3d", "flax", "matplotlib")

# Runs a module or a script as __main__ with the given arguments, then names the heavy modules
# that got imported (atexit runs after argparse's and absl's sys.exit too).
_CHILD = """
import atexit, runpy, sys
heavy = {heavy!r}
atexit.register(lambda: print("IMPORTED:" + ",".join(m for m in heavy if m in sys.modules),
                              file=sys.stderr))
target, sys.argv = sys.argv[1], [sys.argv[1]] + sys.argv[2:]
sys.path.insert(0, {repo!r})  # this checkout's package, wherever the child runs
if target.endswith(".py"):
  runpy.run_path(target, run_name="__main__")
else:
  runpy.run_module(target, run_name="__main__", alter_sys=True)
"""

CASES = [
    ("spinnet_jax.cli.register", "--no_such_flag"),
    ("spinnet_jax.cli.register", "--help"),
    ("spinnet_jax.cli.register", "a.ply", "b.ply", "--units", "ft", "--scale", "2"),
    ("spinnet_jax.cli.describe", "--no_such_flag"),
    ("spinnet_jax.cli.describe", "--help"),
    (str(REPO / "evaluate.py"), "--no_such_flag"),
    (str(REPO / "train.py"), "--no_such_flag"),
]


@pytest.mark.parametrize("command", CASES, ids=[" ".join(c).replace(str(REPO) + "/", "")
                                                for c in CASES])
def test_a_command_line_is_checked_before_jax_and_open3d_load(tmp_path, command):
  result = subprocess.run([sys.executable, "-c", _CHILD.format(heavy=HEAVY, repo=str(REPO)),
                           *command], capture_output=True, text=True, timeout=300, cwd=tmp_path)
  expected = 0 if command[-1] == "--help" else 2
  assert result.returncode == expected, result.stderr[-2000:]
  imported = [line for line in result.stderr.splitlines() if line.startswith("IMPORTED:")]
  assert imported == ["IMPORTED:"], (imported, result.stderr[-2000:])


def test_the_commands_precisions_are_the_networks():
  from spinnet_jax.descriptor import network  # pylint: disable=g-import-not-at-top
  assert common.PRECISIONS == network.PRECISIONS


def test_the_register_help_names_the_packages_defaults():
  # --help is written before JAX loads, so its defaults are literals; they must be the package's.
  from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top
  from spinnet_jax.cli import register  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import pipeline, scene  # pylint: disable=g-import-not-at-top
  text = " ".join(register._parser().format_help().split())  # pylint: disable=protected-access
  assert f"probability is below {keypoints.ADAPTIVE_STOP} " in text, text
  assert f"(default {scene.EDGE_PROBABILITY}, stricter" in text, text
  assert f"(default {pipeline.DEFAULT_KEYPOINTS};" in text, text
