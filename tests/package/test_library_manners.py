"""spinnet_jax as a guest in its user's process: no side effects, per-program XLA options, devices.

The import-order and device tests run in fresh subprocesses, since both depend on what the process
did before spinnet_jax was imported (a JAX backend already created, a forced device count).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spinnet_jax
from spinnet_jax.descriptor import compilation
from helpers import random_model, small_preset, surface_cloud
from helpers import REPO_ROOT as REPO

PRESET = small_preset("3dmatch", points_per_patch=256)


def _run(script: str, **env) -> dict:
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests"),
                                                    str(REPO / "tests" / "training")]), **env)
  result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env,
                          capture_output=True, text=True, timeout=900, check=False, cwd=REPO)
  assert result.returncode == 0, result.stderr[-3000:]
  line = [l for l in result.stdout.splitlines() if l.startswith("RESULT")][-1]
  return json.loads(line[len("RESULT"):])


_IMPORT_AFTER_JAX = """
    import json, logging, os
    import jax, jax.numpy as jnp
    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "SAME",
                                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    x, w = jnp.ones((2, 8, 16, 32)), jnp.ones((3, 3, 32, 16))
    user_hlo = lambda: jax.jit(conv).lower(x, w).compile().as_text()
    before_hlo = user_hlo()            # the user's JAX is up and running first
    environ = dict(os.environ)
    root = (logging.getLogger().level, list(logging.getLogger().handlers))
    import numpy as np
    import spinnet_jax
    from helpers import random_model, small_preset, surface_cloud
    model = random_model(small_preset("3dmatch", points_per_patch=256), seed=1)
    cloud = surface_cloud(np.random.default_rng(0), 3000, 0.5)
    out = spinnet_jax.describe(cloud, cloud[:4], model=model)
    program = spinnet_jax.descriptor.programs.network_program(model.graphdef, model.preset)
    offsets = np.zeros((8, 256, 3), np.float32)
    ours = program.compile(model.params, offsets, cloud[:8].astype(np.float32)).as_text()
    print("RESULT" + json.dumps(dict(
        environ_unchanged=dict(os.environ) == environ,
        root_logger_unchanged=(logging.getLogger().level,
                               list(logging.getLogger().handlers)) == root,
        user_program_unchanged=user_hlo() == before_hlo,
        user_has_ynn=("ynn_fusion" in before_hlo), ours_has_ynn=("ynn_fusion" in ours),
        options=program.options, finite=bool(np.isfinite(out).all()),
        open3d_imported=__import__("sys").modules.get("open3d") is not None)))
"""


def test_import_after_jax_changes_nothing_and_our_programs_carry_their_options():
  report = _run(_IMPORT_AFTER_JAX)
  assert report["environ_unchanged"] and report["root_logger_unchanged"], report
  assert report["user_program_unchanged"], "the user's own programs compile as before"
  assert report["finite"] and not report["open3d_imported"], report
  assert report["options"] == compilation.compiler_options("cpu"), report
  # The compiled network honours the option: no YNNPACK fusion, where XLA's defaults use one.
  assert not report["ours_has_ynn"], report
  if report["options"]:
    assert report["user_has_ynn"], "this jaxlib no longer fuses with YNNPACK: revisit the option"


def test_a_jaxlib_without_the_option_falls_back_to_the_defaults(monkeypatch, caplog):
  monkeypatch.setattr(compilation, "compiler_options",
                      lambda backend=None, precision="float32": {"xla_spinnet_no_such_flag": ""})
  monkeypatch.setattr(compilation, "_REFUSED", set())
  program = compilation.Program(lambda x: 2 * x, "a test program")
  with caplog.at_level(logging.WARNING, logger="spinnet_jax.descriptor.compilation"):
    np.testing.assert_array_equal(np.asarray(program(jnp.arange(3.0))), [0.0, 2.0, 4.0])
  assert "refused the XLA options" in caplog.text and program.options == {}
  again = compilation.Program(lambda x: 3 * x, "another")
  assert again.options == {}, "a refused option set is not tried again"


def test_options_are_chosen_by_backend_and_precision():
  assert compilation.compiler_options("cpu") == {"xla_cpu_experimental_ynn_fusion_type": ""}
  assert compilation.compiler_options("cpu", "bfloat16") == {}, "bf16 dots need YNNPACK (AMX)"
  assert compilation.compiler_options("gpu") == {}


_TWO_DEVICES = """
    import json, re
    import jax, numpy as np
    assert jax.local_device_count() == 2, jax.devices()
    import spinnet_jax
    from helpers import random_model, small_preset, surface_cloud
    model = random_model(small_preset("3dmatch", points_per_patch=256), seed=1)
    cloud = surface_cloud(np.random.default_rng(0), 3000, 0.5)
    described = spinnet_jax.describe(cloud, cloud[:6], model=model)
    patches = np.load({patches!r})
    from_patches = spinnet_jax.describe_patches(patches, model=model)
    program = spinnet_jax.descriptor.programs.network_program(model.graphdef, model.preset)
    network_hlo = program.compile(model.params, np.zeros((8, 256, 3), np.float32),
                                  np.ones((8, 3), np.float32)).as_text()
    np.savez({out!r}, described=described, from_patches=from_patches)
    trips = lambda text: sorted(set(int(n) for n in re.findall(r'known_trip_count":.."n":"(\\d+)"', text)))
    print("RESULT" + json.dumps(dict(
        network_global=network_hlo.count("f32[8,256,3]"), network_local=network_hlo.count("f32[4,256,3]"),
        network_trips=trips(network_hlo))))
"""


@pytest.mark.slow
def test_two_devices_split_the_patches_and_agree_with_one(tmp_path):
  model = random_model(PRESET, seed=1)
  cloud = surface_cloud(np.random.default_rng(0), 3000, 0.5)
  rng = np.random.default_rng(2)
  patches = (cloud[:5, None, :] + rng.normal(size=(5, 256, 3)) * 0.1).astype(np.float32)
  patches[:, -1] = cloud[:5]
  np.save(tmp_path / "patches.npy", patches)
  report = _run(_TWO_DEVICES.format(patches=str(tmp_path / "patches.npy"),
                                    out=str(tmp_path / "two.npz")),
                XLA_FLAGS="--xla_force_host_platform_device_count=2")
  two = np.load(tmp_path / "two.npz")
  np.testing.assert_allclose(two["described"],
                             spinnet_jax.describe(cloud, cloud[:6], model=model), atol=1e-5)
  np.testing.assert_allclose(two["from_patches"],
                             spinnet_jax.describe_patches(patches, model=model), atol=1e-5)
  # Each device holds and loops over its half of the batch; none gathers the whole one.
  assert report["network_global"] == 0 and report["network_local"] > 0, report
  assert 8 not in report["network_trips"], report


_TRAIN_STEP_HLO = """
    import json, re
    import jax, numpy as np
    from test_training import tiny_config
    from spinnet_jax.training import loop
    trainer = loop.Trainer(tiny_config("unused", "unused"), steps_per_epoch=10)
    rng = np.random.default_rng(0)
    batch = {f"{role}_{kind}": rng.normal(size=(4,) + shape).astype(np.float32)
             for role in ("anchor", "positive") for kind, shape in
             (("offsets", (64, 3)), ("keypoints", (3,)))}
    text = trainer.train_step.lower(trainer.state, trainer.device_batch(batch)).compile().as_text()
    print("RESULT" + json.dumps(dict(global_rows=text.count("f32[4,64,3]"),
                                     local_rows=text.count("f32[2,64,3]"))))
"""


@pytest.mark.slow
def test_training_splits_the_spatial_transformer_across_devices():
  # GSPMD all-gathered the sharded batch into the transformer's lax.map (every device computed
  # the whole global batch); training/loop.py's shard_map keeps each device on its rows.
  report = _run(_TRAIN_STEP_HLO, XLA_FLAGS="--xla_force_host_platform_device_count=2")
  assert report["global_rows"] == 0 and report["local_rows"] > 0, report


def test_persistent_cache_is_only_switched_on_when_asked(tmp_path, monkeypatch):
  updates = {}
  monkeypatch.setattr(jax.config, "update", lambda name, value: updates.__setitem__(name, value))
  monkeypatch.setenv("SPINNET_JAX_HOME", str(tmp_path))
  directory = spinnet_jax.enable_persistent_cache()
  assert directory == tmp_path / "xla_cache" and directory.is_dir()
  assert updates["jax_compilation_cache_dir"] == str(directory)


def test_library_modules_leave_process_state_alone():
  """A source scan: only the entry-point modules (cli/common.py, cli/register.py, cli/describe.py)
  may install filters or set logging up."""
  forbidden = [(re.compile(r"(?<![.\w])logging\."
                           r"(info|warning|error|debug|exception|basicConfig)\("),
                "root-logger call (use logging.getLogger(__name__))"),
               (re.compile(r"\.addFilter\(|\.addHandler\("), "process-wide log filter or handler"),
               (re.compile(r"matplotlib\.use\(|import matplotlib\.pyplot"),
                "matplotlib backend state"),
               (re.compile(r"os\.environ\[[^]]+\]\s*=|os\.environ\.(update|setdefault)\(|putenv\("),
                "environment edit")]
  package = pathlib.Path(spinnet_jax.__file__).parent
  found = []
  for path in sorted(package.rglob("*.py")):
    if path.relative_to(package).as_posix() in ("cli/common.py", "cli/register.py",
                                                "cli/describe.py"):
      continue
    for number, line in enumerate(path.read_text().splitlines(), 1):
      for pattern, what in forbidden:
        if pattern.search(line):
          found.append(f"{path.relative_to(package)}:{number}: {what}: {line.strip()}")
  assert not found, "\n".join(found)


def test_code_cites_the_repository_not_files_outside_it():
  """The package, its tests, benchmarks and docs point to docs/ (model.md, speed.md), never to the
  development checkout's notes beside the repository, which a user does not have (docs/speed.md
  cited the performance notes there)."""
  outside = ("SPEC" + ".md", "PERF" + "_NOTES", "STYLE" + ".md")
  found = []
  sources = [path for folder in (REPO / "spinnet_jax", REPO / "tests", REPO / "configs",
                                 REPO / "benchmarks") for path in sorted(folder.rglob("*.py"))]
  sources += sorted((REPO / "docs").glob("*.md")) + [REPO / "README.md",
                                                     REPO / "benchmarks" / "README.md"]
  for path in sources:
    for number, line in enumerate(path.read_text().splitlines(), 1):
      if any(name in line for name in outside):
        found.append(f"{path.relative_to(REPO)}:{number}: {line.strip()}")
  assert not found, "\n".join(found)
