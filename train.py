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

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py).", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None,
                               "Run folder (checkpoints, metrics.jsonl); default runs/<config name>.")

def _define_distributed_flags():
  from spinnet_jax import distributed  # pylint: disable=g-import-not-at-top
  return distributed.define_absl_flags()


_JOIN_JOB = _define_distributed_flags()
flags.mark_flags_as_required(["config"])


_VERBOSE = flags.DEFINE_bool("verbose", False, "Show the traceback of an error.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  from spinnet_jax import cli  # pylint: disable=g-import-not-at-top
  try:
    return _train()
  except cli.user_errors() as e:
    cli.report_user_error("train.py", e, _VERBOSE.value)
    return 2


def _train() -> int:
  import jax  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax import checkpoints, distributed  # pylint: disable=g-import-not-at-top
  from spinnet_jax.training import loop  # pylint: disable=g-import-not-at-top
  _JOIN_JOB()
  spinnet_jax.enable_persistent_cache()
  workdir = _WORKDIR.value or str(
      pathlib.Path("runs") / pathlib.Path(config_flags.get_config_filename(flags.FLAGS["config"])).stem)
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
  from spinnet_jax.cli import quiet_startup_noise  # pylint: disable=g-import-not-at-top
  quiet_startup_noise()
  app.run(main)
