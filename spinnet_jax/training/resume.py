"""What resuming a training run checks: the config against the checkpoint's, and metrics.jsonl.

A resumed run must be the same experiment: a config change to anything that shapes the model,
the batches, the loss or the optimiser is refused (the best step would otherwise be chosen by
validation losses that are not comparable), while durations, logging and paths may change.
`trim_metrics` drops the metrics a dead run wrote past its last checkpoint, and the partial last
line of a run killed mid-write.
"""

from __future__ import annotations

import json
import logging
import pathlib
from typing import Any

from spinnet_jax import files
from spinnet_jax.descriptor import checkpoints

logger = logging.getLogger(__name__)

# Config fields a resumed run may change: they decide how long it runs, what it logs and where
# it finds its files, not what is learnt. Any other change (preset, batch, data, loss, optimiser,
# seed, validation draws) would mix two experiments in one workdir, and the best step would be
# chosen by validation losses that are not comparable.
HARMLESS_CONFIG_FIELDS = frozenset({
    "name", "num_epochs", "num_train_steps", "log_every_steps", "checkpoint_every_steps",
    "keep_checkpoints", "data.root", "data.cache_dir", "data.prefetch", "eval.every_steps",
})


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if not isinstance(tree, dict):
    return {prefix: tree}
  out = {}
  for key, value in tree.items():
    out.update(_flatten(value, f"{prefix}{key}."))
  return {k.rstrip("."): v for k, v in out.items()}


def check_resumed_config(stored: dict, config: dict, workdir: pathlib.Path, step: int) -> None:
  """Raises if the config differs from a resumed checkpoint's in a field that shapes the run.

  Args:
    stored: the config saved with the checkpoint (JSON).
    config: the config of this run, as JSON (`json.loads(config.to_json_best_effort())`).
    workdir: the run's folder, for the message.
    step: the step being resumed, for the message.

  Raises:
    checkpoints.ConfigMismatchError: a field outside `HARMLESS_CONFIG_FIELDS` differs. Harmless
      changes and fields the checkpoint predates are logged.
  """
  old, new = _flatten(stored), _flatten(config)
  changed = {k: (old[k], new.get(k)) for k in old if old[k] != new.get(k)}
  added = sorted(k for k in new if k not in old)
  harmful = {k: v for k, v in changed.items() if k not in HARMLESS_CONFIG_FIELDS}
  if harmful:
    listing = "; ".join(f"{k}: {a!r} in the checkpoint, {b!r} now" for k, (a, b) in
                        sorted(harmful.items()))
    restore = " ".join(f"--config.{k}={json.dumps(a)}" for k, (a, _) in sorted(harmful.items()))
    raise checkpoints.ConfigMismatchError(
        f"Cannot resume step {step} of {workdir} with this config: {listing}. These fields shape "
        "the model, the batches or the loss, so one workdir would mix two experiments. To fix: "
        f"start a new run in a new workdir (--workdir {workdir}-2), or resume with the stored "
        f"values ({restore}).")
  for key in sorted(set(changed) - set(harmful)):
    logger.info("Resuming with %s changed from %r to %r (a harmless field).", key,
                 *changed[key])
  if added:
    logger.info("The checkpoint predates the config fields %s; using their current values.",
                 ", ".join(added))


def trim_metrics(path: pathlib.Path, last_step: int) -> None:
  """Drops lines past `last_step` (written by a run that died after its last checkpoint).

  A line that does not parse (the partial last line of a run killed mid-write) is dropped too,
  with a warning.
  """
  if not path.exists():
    return
  kept, broken = [], 0
  for line in path.read_text().splitlines():
    if not line.strip():
      continue
    try:
      record = json.loads(line)
    except ValueError:
      broken += 1
      continue
    if record.get("step", 0) <= last_step:
      kept.append(line)
  if broken:
    logger.warning("%s: dropped %d unreadable line(s) (a run killed while writing it).", path,
                    broken)
  files.write_text(path, "".join(line + "\n" for line in kept))
