r"""Trains SpinNet: `python train.py --config configs/smoke.py [--workdir runs/smoke]`.

All logic lives in `spinnet_jax.training.loop.train_and_evaluate`; this file only parses flags.
Override any config field on the command line (`--config.batch_size=32`); a misspelt field is an
error. Rerunning the same command resumes from the latest checkpoint in the workdir. For
multi-process training pass --coordinator_address HOST:PORT --num_processes N --process_id I to
every process, or --distributed alone where JAX detects the cluster (SLURM, Open MPI, k8s); see
docs/scaling.md. Each process feeds its rows of every global batch; the result equals one process
with the same global batch.
"""

from __future__ import annotations

import pathlib
import sys

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py).", lock_config=True)
_WORKDIR = flags.DEFINE_string(
    "workdir", None, "Run folder (checkpoints, metrics.jsonl); default runs/<config name>.")

def _define_distributed_flags():
  from spinnet_jax import distributed  # pylint: disable=g-import-not-at-top
  return distributed.define_absl_flags()


_JOIN_JOB = _define_distributed_flags()
flags.mark_flags_as_required(["config"])


_VERBOSE = flags.DEFINE_bool("verbose", False, "Show the traceback of an error, debug logs and "
                              "absl's own log format.")

# What `python train.py --help` opens with (the docstring above is for readers of this file).
USAGE = """Trains SpinNet descriptors, or fine-tunes the released weights on your data.

  python train.py --config configs/smoke.py          # synthetic rooms: minutes on a CPU
  python train.py --config configs/3dmatch.py --config.data.root=/data/3DMatch/train
  python train.py --config configs/3dmatch.py --config.data.root=... --config.init_from=3dmatch

The 3DMatch training data as downloaded (--config.data.format):

  python train.py --config configs/3dmatch.py --config.data.format=spinnet_patches \\
      --config.data.root=/data/3DMatch/patches        # SpinNet's released train/, val/ pickles
  python train.py --config configs/3dmatch.py --config.data.format=predator \\
      --config.data.root=/data/GeoTransformer/data/3DMatch   # metadata/train.pkl, data/train/
  python train.py --config configs/3dmatch.py --config.data.format=predator \\
      --config.data.root=/data/Predator/data/indoor \\
      --config.data.metadata=/data/Predator/configs/indoor/train_info.pkl

Checkpoints and metrics.jsonl go into the run folder (--workdir, default runs/<config name>/);
rerunning the same command resumes from its latest checkpoint. When it finishes, it prints the
command that evaluates the best checkpoint (python evaluate.py --model <workdir>). Any config
field below can be overridden with --config.FIELD=VALUE. A bad flag, config field or input ends
with one error line and exit status 2 (--verbose adds the traceback).
"""


def _config_file(argv) -> str:
  """The --config file named on the command line, or '' when there is none."""
  for n, arg in enumerate(argv):
    if arg.startswith("--config="):
      return arg.split("=", 1)[1]
    if arg == "--config" and n + 1 < len(argv):
      return argv[n + 1]
  return ""


def _config_fields(config, prefix="--config.") -> list[str]:
  lines = []
  for key, value in config.items():
    if hasattr(value, "items"):
      lines.extend(_config_fields(value, f"{prefix}{key}."))
    else:
      lines.append(f"  {prefix}{key}={value!r}")
  return lines


def _help_text(argv) -> str:
  """USAGE, the flags, and the config fields with their defaults (of --config, if given)."""
  import importlib.util  # pylint: disable=g-import-not-at-top
  path = _config_file(argv)
  if path and pathlib.Path(path).is_file():
    spec = importlib.util.spec_from_file_location("train_help_config", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config, source = module.get_config(), path
  else:
    from spinnet_jax.training import defaults  # pylint: disable=g-import-not-at-top
    config, source = defaults.default_config("3dmatch"), "the published 3DMatch settings"
    if path:
      source += f" ({path} is not a file)"
  return (f"{USAGE}\nFlags:\n{flags.FLAGS.main_module_help()}\n\nConfig fields and their "
          f"defaults ({source}; a config file sets some of them):\n" +
          "\n".join(_config_fields(config)))


def _check_config() -> None:
  """Loads the config file now, so that a missing or broken one is a one-line error."""
  path = config_flags.get_config_filename(flags.FLAGS["config"])
  if not pathlib.Path(path).is_file():
    raise FileNotFoundError(f"--config {path}: no such file (the configs are in configs/*.py, "
                            "e.g. --config configs/smoke.py)")
  _ = _CONFIG.value  # ml_collections reports a failed load only when the value is read


def main(argv):
  from spinnet_jax.cli import common as cli  # pylint: disable=g-import-not-at-top
  cli.plain_log_lines(_VERBOSE.value)
  if len(argv) > 1:
    print(f"train.py: error: unexpected arguments: {' '.join(argv[1:])} (see train.py --help)",
          file=sys.stderr)
    return 2
  try:
    return _train()
  except cli.user_errors() as e:
    cli.report_user_error("train.py", e, _VERBOSE.value)
    return 2


def _train() -> int:
  import jax  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import checkpoints  # pylint: disable=g-import-not-at-top
  from spinnet_jax import distributed  # pylint: disable=g-import-not-at-top
  from spinnet_jax.training import loop  # pylint: disable=g-import-not-at-top
  _JOIN_JOB()
  spinnet_jax.enable_persistent_cache()
  workdir = _WORKDIR.value or str(
      pathlib.Path("runs") /
      pathlib.Path(config_flags.get_config_filename(flags.FLAGS["config"])).stem)
  logging.info("Workdir %s; devices: %s. Preparing data, then compiling the train step (the "
               "first step takes a while; the ETA starts after it).", workdir, jax.devices())
  summary = loop.train_and_evaluate(_CONFIG.value, workdir)
  best = summary.get("best_step")
  lines = [f"Trained {summary['steps']} steps in {workdir}."]
  if summary.get("train_losses"):
    (first_step, first), (last_step, last) = summary["train_losses"][0], summary["train_losses"][-1]
    lines.append(f"Training loss {first:.4f} (step {first_step}) -> {last:.4f} (step {last_step}).")
  if "val_loss" in summary:
    lines.append(f"Last validation: loss {summary['val_loss']:.4f}, hardest-pair accuracy "
                 f"{summary['val_accuracy']:.3f}.")
  if best is not None:
    lines.append(f"Best checkpoint (lowest validation loss): step {best}, "
                 f"{pathlib.Path(workdir) / checkpoints.CHECKPOINT_SUBDIR / str(best)}")
  lines.append(f"Evaluate it with: python evaluate.py --model {workdir}")
  if distributed.is_main_process():
    print("\n".join(lines))
  return 0


if __name__ == "__main__":
  from spinnet_jax.cli import common as cli  # pylint: disable=g-import-not-at-top
  cli.quiet_startup_noise()
  if any(a in ("-h", "--help", "-?", "--helpshort") for a in sys.argv[1:]):
    print(_help_text(sys.argv))
    sys.exit(0)  # absl's own --help exits 1
  app.run(main, flags_parser=cli.absl_flags_parser("train.py", check=_check_config))
