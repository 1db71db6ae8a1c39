r"""Trains SpinNet: `python train.py --config configs/smoke.py [--workdir runs/smoke]`.

All logic lives in `spinnet_jax.training.loop.train_and_evaluate`; this file only parses flags.
Override any config field on the command line (`--config.batch_size=32`); a misspelt field is an
error. Rerunning the same command resumes from the latest checkpoint in the workdir. For
multi-host training call with --distributed on every host (it runs `jax.distributed.initialize()`,
which reads the coordinator address and process ids from the cluster environment).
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
_DISTRIBUTED = flags.DEFINE_bool("distributed", False,
                                 "Call jax.distributed.initialize() first (multi-host training).")
flags.mark_flags_as_required(["config"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  import jax  # pylint: disable=g-import-not-at-top
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  from spinnet_jax.training import loop  # pylint: disable=g-import-not-at-top
  spinnet_jax.enable_persistent_cache()
  if _DISTRIBUTED.value:
    jax.distributed.initialize()
  workdir = _WORKDIR.value or str(
      pathlib.Path("runs") / pathlib.Path(config_flags.get_config_filename(flags.FLAGS["config"])).stem)
  logging.info("Workdir %s; devices: %s", workdir, jax.devices())
  summary = loop.train_and_evaluate(_CONFIG.value, workdir)
  logging.info("Done: %s", {k: v for k, v in summary.items() if k != "train_losses"})


if __name__ == "__main__":
  app.run(main)
