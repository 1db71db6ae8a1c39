"""What resuming a training run checks: the config and the data against the checkpoint's, and
metrics.jsonl.

A resumed run must be the same experiment: a config change to anything that shapes the model,
the batches, the loss or the optimiser is refused (the best step would otherwise be chosen by
validation losses that are not comparable), while durations, logging and paths may change.
`check_resumed_data` compares the pairs themselves: data.root may point elsewhere, but other
pairs (another hash or count in the data manifest) are refused unless the config says
resume_on_other_data, and then the switch is recorded in the manifest of the later checkpoints.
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
# chosen by validation losses that are not comparable. data.root is a path: the data found there
# is compared by `check_resumed_data`.
HARMLESS_CONFIG_FIELDS = frozenset({
    "name", "num_epochs", "num_train_steps", "log_every_steps", "checkpoint_every_steps",
    "keep_checkpoints", "data.root", "data.cache_dir", "data.prefetch", "eval.every_steps",
    "resume_on_other_data",
})

# What identifies a data set in its manifest (`data.pairs_manifest`, `patch_files` describe): its
# pairs (or released patch files) and their number, not the folder they are read from.
DATA_IDENTITY_FIELDS = ("num_pairs", "pairs_sha256", "num_patches", "files_sha256")
# The manifest entry listing the data switches of a run (--config.resume_on_other_data=True).
DATA_SWITCHES = "data_switches"
_SPLIT_NAMES = {"train": "training", "val": "validation"}


class DataMismatchError(checkpoints.ConfigMismatchError):
  """A resume on other training or validation pairs than the checkpoint was trained on."""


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


def _identity(manifest: dict) -> dict[str, Any]:
  return {k: manifest[k] for k in DATA_IDENTITY_FIELDS if k in manifest}


def _differs(stored: dict, current: dict) -> bool:
  """Whether two manifests of a split name other data (fields a checkpoint predates are not
  compared)."""
  old, new = _identity(stored), _identity(current)
  return any(old[k] != new[k] for k in old.keys() & new.keys())


def describe_data(manifest: dict, root: str = "") -> str:
  """'12 pairs in /data/3DMatch (sha256 1a2b3c4d)'; `root` for a manifest without one."""
  where = manifest.get("root") or root or manifest.get("dataset", "?")
  if "num_pairs" in manifest:
    size, digest = f"{manifest['num_pairs']} pairs", manifest.get("pairs_sha256", "")
  else:
    size = f"{manifest.get('num_patches', '?')} patches"
    digest = manifest.get("files_sha256", "")
  return f"{size} in {where}" + (f" (sha256 {digest[:8]})" if digest else "")


def check_resumed_data(stored: dict, manifest: dict, *, stored_root: str, root: str,
                       allow: bool, workdir: pathlib.Path, step: int) -> dict:
  """Refuses a resume on other pairs than the checkpoint's; returns the manifest to save.

  Args:
    stored: the data manifest saved with the checkpoint ({'train': ..., 'val': ...}, and the
      run's earlier data switches).
    manifest: the data manifest of this run.
    stored_root, root: the checkpoint's and this run's data.root, for data sets whose manifest
      names no folder.
    allow: config.resume_on_other_data: continue on other data with a warning.
    workdir, step: the run's folder and the step being resumed, for the messages.

  Returns:
    `manifest` with the stored data switches, and this one if the data changed (`allow`): what
    the checkpoints from here on record, so that a reader knows the run switched data at `step`.

  Raises:
    DataMismatchError: the training or validation pairs differ (another hash or count) and
      `allow` is False. The same pairs under another root are the same data.
  """
  splits = [s for s in manifest if isinstance(manifest[s], dict) and isinstance(stored.get(s),
                                                                               dict)]
  changed = [s for s in splits if _differs(stored[s], manifest[s])]
  switches = list(stored.get(DATA_SWITCHES, []))
  if changed:
    listing = "; ".join(
        f"the checkpoint's {_SPLIT_NAMES.get(s, s)} data is {describe_data(stored[s], stored_root)}"
        f" and this run's is {describe_data(manifest[s], root)}" for s in changed)
    effects = []
    if "train" in changed:
      effects.append("the pair count sets the epoch length, so the learning-rate schedule and "
                     "the batch stream would not continue the run's")
    if set(changed) - {"train"}:
      effects.append("validation losses, and so the choice of the best checkpoint, would not be "
                     "comparable")
    if not allow:
      raise DataMismatchError(
          f"Cannot resume step {step} of {workdir} on other data: {listing}. In one workdir, "
          f"{' and '.join(effects)}. To fix: start a new run in a new workdir (--workdir "
          f"{workdir}-2), point --config.data.root back at the checkpoint's data, or continue on "
          f"this data on purpose with --config.resume_on_other_data=True (the checkpoints then "
          f"record the switch at step {step}).")
    logger.warning(
        "Resuming step %d of %s on other data, as --config.resume_on_other_data=True asks: %s. "
        "From step %d on, the epoch length, learning-rate schedule and batch stream follow this "
        "data; the checkpoints record the switch (%s in their data manifest).", step, workdir,
        listing, step, DATA_SWITCHES)
    switches.append({"step": step, "changed": changed,
                     "from": {s: stored[s] for s in stored if s != DATA_SWITCHES}})
  return dict(manifest, **{DATA_SWITCHES: switches}) if switches else manifest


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
