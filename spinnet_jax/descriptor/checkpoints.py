"""Orbax checkpoints of SpinNet models and of training runs, with checksums (the only orbax user).

A *model directory* holds two Orbax items: `model` (the network's parameters and BatchNorm running
statistics as plain nested dicts of arrays) and `metadata` (JSON: the preset the weights go with
and where they came from). `save_model` writes one; `restore_network` reads one back. A *training
workdir* keeps a `CheckpointManager` under `<workdir>/checkpoints/` whose every step directory is
a model directory plus the training items (optimizer state, step, RNG, data position, config,
data manifest), so the step with the lowest validation loss loads directly and `TrainCheckpoints`
resumes a run exactly where it stopped. Every save records the SHA-256 of each file it wrote in
`checksums.json`; every load verifies them first, because a flipped byte in an array file
otherwise loads as plausible, different weights. On resume a damaged step is moved aside to
`checkpoints_damaged/` (never deleted) and the newest step that verifies is used instead.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import pathlib
import shutil
from typing import Any, Callable, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from spinnet_jax.descriptor import presets
from spinnet_jax.errors import InputError
# CHECKSUMS_FILE, CheckpointIntegrityError and verify_checksums are part of this module's API too.
from spinnet_jax.weights.integrity import (CHECKSUMS_FILE, CheckpointIntegrityError,
                                           describe_checkpoint, record_checksums,
                                           verify_checksums)

MODEL_ITEM = "model"
METADATA_ITEM = "metadata"
TRAIN_ITEM = "train_state"
DATA_ITEM = "data"
CONFIG_ITEM = "config"
MANIFEST_ITEM = "manifest"
CHECKPOINT_SUBDIR = "checkpoints"
VALIDATION_METRIC = "val_loss"
DAMAGED_SUBDIR = "checkpoints_damaged"
_FORMAT = "spinnet_jax.model/1"

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike


def network_variables(network: nnx.Module) -> dict[str, Any]:
  """The network's state as plain nested dicts: {'params': ..., 'batch_stats': ...}."""
  return {"params": nnx.to_pure_dict(nnx.state(network, nnx.Param)),
          "batch_stats": nnx.to_pure_dict(nnx.state(network, nnx.BatchStat))}


def load_network_variables(network: nnx.Module, variables: Mapping[str, Any]) -> None:
  """Writes `variables` (as from `network_variables`) into `network` in place."""
  for kind, name in ((nnx.Param, "params"), (nnx.BatchStat, "batch_stats")):
    state = nnx.state(network, kind)
    try:
      nnx.replace_by_pure_dict(state, variables[name])
    except (KeyError, ValueError) as e:
      raise InputError(f"Checkpoint {name} do not fit this SpinNet network ({e}); was it written "
                       "by another version of the architecture?") from e
    nnx.update(network, state)


def _metadata(preset: presets.Preset, source: str) -> dict[str, Any]:
  return {"format": _FORMAT, "preset": dataclasses.asdict(preset), "source": source}


def _preset_from_metadata(metadata: Mapping[str, Any], where: pathlib.Path) -> presets.Preset:
  if metadata.get("format") != _FORMAT:
    raise InputError(f"{where} has metadata of format {metadata.get('format')!r}; expected "
                     f"{_FORMAT!r} (written by spinnet_jax.descriptor.checkpoints.save_model).")
  try:
    return presets.Preset(**metadata["preset"])
  except TypeError as e:
    raise InputError(f"{where}: the stored preset {metadata['preset']} does not match "
                     f"spinnet_jax.descriptor.presets.Preset ({e}).") from e


class ConfigMismatchError(InputError):
  """A run cannot resume: its config differs from the checkpoint's in a field that matters."""


def save_model(model, directory: PathLike, *, overwrite: bool = False) -> pathlib.Path:
  """Saves a `SpinNetModel` (parameters, batch statistics and preset) as an Orbax checkpoint.

  Args:
    model: a `spinnet_jax.descriptor.model.SpinNetModel`.
    directory: where to write; it must not exist yet unless `overwrite`.
    overwrite: replace an existing checkpoint at `directory`.

  Returns:
    The absolute directory written (with its checksums), loadable with `load_pretrained`.
  """
  directory = pathlib.Path(directory).absolute()
  if directory.exists() and not overwrite:
    raise FileExistsError(f"{directory} already exists; pass overwrite=True to replace it.")
  with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
    checkpointer.save(
        directory,
        ocp.args.Composite(**{
            MODEL_ITEM: ocp.args.StandardSave(network_variables(model.network)),
            METADATA_ITEM: ocp.args.JsonSave(_metadata(model.preset, model.source)),
        }),
        force=overwrite)
  record_checksums(directory)
  return directory


def _is_model_directory(path: pathlib.Path) -> bool:
  return (path / MODEL_ITEM).is_dir() and (path / METADATA_ITEM).is_dir()


def _step_dirs(checkpoint_dir: pathlib.Path) -> list[int]:
  if not checkpoint_dir.is_dir():
    return []
  return sorted(int(p.name) for p in checkpoint_dir.iterdir()
                if p.name.isdigit() and _is_model_directory(p))


def _read_metrics(step_dir: pathlib.Path) -> dict | None:
  """The metrics Orbax stored with a step (`metrics/metrics`), or None if absent or unreadable.

  Read directly rather than through a CheckpointManager, which fails as a whole on one damaged
  step, so a damaged step only drops out of the choice of the best one.
  """
  path = step_dir / "metrics" / "metrics"
  try:
    metrics = json.loads(path.read_text())
  except (OSError, ValueError) as e:
    if path.exists():
      logger.warning("Cannot read the metrics of %s (%s); it is not considered for the best "
                     "step.", describe_checkpoint(step_dir), e)
    return None
  return metrics if isinstance(metrics, dict) else None


def best_step(workdir: PathLike) -> int:
  """The step of a training workdir's checkpoint with the lowest validation loss.

  Falls back to the latest step (with a warning) where no checkpoint has a validation loss.
  """
  workdir = pathlib.Path(workdir)
  checkpoint_dir = workdir / CHECKPOINT_SUBDIR
  steps = _step_dirs(checkpoint_dir)
  if not steps:
    raise FileNotFoundError(
        f"No checkpoint steps in {checkpoint_dir} (expected step folders such as "
        f"{checkpoint_dir}/1000/{MODEL_ITEM}); has the training run saved its first checkpoint?")
  losses = {}
  for step in steps:
    metrics = _read_metrics(checkpoint_dir / str(step))
    if metrics and isinstance(metrics.get(VALIDATION_METRIC), (int, float)):
      losses[step] = float(metrics[VALIDATION_METRIC])
  if not losses:
    logger.warning("No checkpoint in %s has a %s; using the latest step %d.", checkpoint_dir,
                   VALIDATION_METRIC, steps[-1])
    return steps[-1]
  return min(losses, key=lambda s: (losses[s], -s))


def resolve_model_directory(path: PathLike) -> pathlib.Path:
  """Maps a model directory, a training workdir or its checkpoints/ folder to a model directory."""
  path = pathlib.Path(path).absolute()
  if not path.exists():
    raise FileNotFoundError(f"No checkpoint at {path}: the path does not exist.")
  if _is_model_directory(path):
    return path
  workdir = path.parent if path.name == CHECKPOINT_SUBDIR else path
  if (workdir / CHECKPOINT_SUBDIR).is_dir():
    step = best_step(workdir)
    logger.info("Loading step %d (lowest %s) of the training run in %s.", step,
                VALIDATION_METRIC, workdir)
    return workdir / CHECKPOINT_SUBDIR / str(step)
  contents = sorted(p.name for p in path.iterdir())[:10] if path.is_dir() else "not a folder"
  raise InputError(
      f"{path} is not a SpinNet checkpoint. Expected either a model directory written by "
      f"save_model (sub-folders {MODEL_ITEM}/ and {METADATA_ITEM}/) or a training workdir "
      f"(sub-folder {CHECKPOINT_SUBDIR}/<step>/); found: {contents}.")


def _load_fix(directory: pathlib.Path) -> str:
  if directory.name.isdigit() and directory.parent.name == CHECKPOINT_SUBDIR:
    others = [s for s in _step_dirs(directory.parent) if str(s) != directory.name]
    return (f"To fix: load another step ({directory.parent}/<step>; steps there: {others}), or "
            f"rerun the training command on {directory.parent.parent}: resuming moves a damaged "
            f"step to {DAMAGED_SUBDIR}/ and continues from the newest step that verifies.")
  return ("To fix: copy the model directory again from where it came from (a backup or the "
          "training workdir), or save the model again with save_model.")


def restore_network(path: PathLike):
  """Reads a model directory (or a workdir's best step) after verifying its checksums.

  Args:
    path: as for `spinnet_jax.descriptor.model.restore_model`.

  Returns:
    (network, preset, source): a `SpinNet` in inference mode, its `Preset` and a description of
    where it came from.

  Raises:
    CheckpointIntegrityError: a file differs from its recorded checksum (names step, file, fix).
  """
  from spinnet_jax.descriptor import network as network_lib  # pylint: disable=g-import-not-at-top

  directory = resolve_model_directory(path)
  fix = _load_fix(directory)
  verify_checksums(directory, items=(MODEL_ITEM, METADATA_ITEM), fix=fix)
  network = network_lib.unfilled_spinnet()
  target = jax.tree.map(lambda v: np.zeros(v.shape, v.dtype), network_variables(network))
  with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
    try:
      restored = checkpointer.restore(directory, ocp.args.Composite(**{
          MODEL_ITEM: ocp.args.StandardRestore(target),
          METADATA_ITEM: ocp.args.JsonRestore(),
      }))
    # Orbax and tensorstore raise many types on damaged files (an unverifiable old checkpoint).
    except Exception as e:  # pylint: disable=broad-except
      raise CheckpointIntegrityError(
          f"Could not restore the SpinNet variables of {describe_checkpoint(directory)} "
          f"({type(e).__name__}: {str(e)[:300]}). {fix}") from e
  preset = _preset_from_metadata(restored[METADATA_ITEM], directory)
  load_network_variables(network, restored[MODEL_ITEM])
  network.eval()
  return network, preset, f"{restored[METADATA_ITEM]['source']} via {directory}"


def move_aside(step_dir: pathlib.Path) -> pathlib.Path:
  """Moves a damaged step folder to `<workdir>/checkpoints_damaged/<step>[-n]` (never deletes)."""
  damaged = step_dir.parent.parent / DAMAGED_SUBDIR
  damaged.mkdir(exist_ok=True)
  target, n = damaged / step_dir.name, 1
  while target.exists():
    target, n = damaged / f"{step_dir.name}-{n}", n + 1
  shutil.move(str(step_dir), str(target))
  return target


def _validation_loss(metrics: Mapping[str, float]) -> float:
  """What Orbax ranks steps by: the validation loss; +inf for a half-epoch snapshot, saved with
  empty metrics (Orbax warns at every step saved with none), so it never ranks best."""
  return float(metrics.get(VALIDATION_METRIC, math.inf))


class TrainCheckpoints:
  """A training workdir's checkpoints: periodic saves, the last few and the best kept.

  Every step folder holds the model items (so `restore_network` reads it), the training state
  (optimizer state, step, RNG), the data position, the config, the data manifest and the
  checksums of all its files.
  """

  def __init__(self, workdir: PathLike, *, keep_last: int = 3):
    self.directory = pathlib.Path(workdir).absolute() / CHECKPOINT_SUBDIR
    self._keep_last = keep_last
    self._manager = self._open()

  def _open(self) -> ocp.CheckpointManager:
    policy = ocp.checkpoint_managers.AnyPreservationPolicy([
        ocp.checkpoint_managers.LatestN(n=self._keep_last),
        # reverse=True sorts by descending loss; BestN keeps the tail, the lowest loss.
        ocp.checkpoint_managers.BestN(get_metric_fn=_validation_loss, reverse=True, n=1,
                                      keep_checkpoints_without_metrics=False),
    ])
    return ocp.CheckpointManager(
        self.directory,
        options=ocp.CheckpointManagerOptions(
            preservation_policy=policy, best_fn=_validation_loss,
            best_mode="min", enable_async_checkpointing=False, create=True),
        item_names=(MODEL_ITEM, METADATA_ITEM, TRAIN_ITEM, DATA_ITEM, CONFIG_ITEM,
                    MANIFEST_ITEM))

  def all_steps(self) -> list[int]:
    return list(self._manager.all_steps())

  def latest_step(self) -> int | None:
    return self._manager.latest_step()

  def best_step(self) -> int | None:
    return self._manager.best_step()

  def save(self, step: int, *, network_vars: Mapping[str, Any], train_state: Mapping[str, Any],
           preset: presets.Preset, source: str, data_position: Mapping[str, Any],
           config: Mapping[str, Any], manifest: Mapping[str, Any],
           metrics: Mapping[str, float] | None = None) -> None:
    """Saves one step (atomically: a half-written step is never listed) and its checksums."""
    self._manager.save(step, args=ocp.args.Composite(**{
        MODEL_ITEM: ocp.args.StandardSave(dict(network_vars)),
        METADATA_ITEM: ocp.args.JsonSave(_metadata(preset, source)),
        TRAIN_ITEM: ocp.args.StandardSave(dict(train_state)),
        DATA_ITEM: ocp.args.JsonSave(dict(data_position)),
        CONFIG_ITEM: ocp.args.JsonSave(dict(config)),
        MANIFEST_ITEM: ocp.args.JsonSave(dict(manifest)),
    }), metrics={k: float(v) for k, v in (metrics or {}).items()}, force=True)
    self._manager.wait_until_finished()
    if jax.process_index() == 0:
      record_checksums(self.directory / str(step))

  def read_config(self, step: int) -> dict[str, Any]:
    """The config stored with a step (JSON), without reading its arrays."""
    return self._manager.restore(step, args=ocp.args.Composite(**{
        CONFIG_ITEM: ocp.args.JsonRestore()}))[CONFIG_ITEM]

  def restore(self, step: int, *, network_vars: Any, train_state: Any,
              verify: bool = True) -> dict[str, Any]:
    """Restores a step into the given target trees (their shapes, dtypes and shardings).

    Returns:
      A dict with keys 'network_vars', 'train_state', 'data_position', 'config', 'manifest'.

    Raises:
      CheckpointIntegrityError: a file of the step differs from its recorded checksum.
    """
    steps = self.all_steps()
    if step not in steps:
      raise FileNotFoundError(f"No checkpoint step {step} in {self.directory}; steps that exist: "
                              f"{steps}.")
    if verify:
      step_dir = self.directory / str(step)
      verify_checksums(step_dir, fix=_load_fix(step_dir))
    restored = self._manager.restore(step, args=ocp.args.Composite(**{
        MODEL_ITEM: ocp.args.StandardRestore(network_vars),
        TRAIN_ITEM: ocp.args.StandardRestore(train_state),
        DATA_ITEM: ocp.args.JsonRestore(),
        CONFIG_ITEM: ocp.args.JsonRestore(),
        MANIFEST_ITEM: ocp.args.JsonRestore(),
    }))
    return {"network_vars": restored[MODEL_ITEM], "train_state": restored[TRAIN_ITEM],
            "data_position": restored[DATA_ITEM], "config": restored[CONFIG_ITEM],
            "manifest": restored[MANIFEST_ITEM]}

  def restore_latest(self, *, network_vars: Any, train_state: Any,
                     check_config: Callable[[dict, int], None] | None = None
                     ) -> tuple[int, dict[str, Any] | None]:
    """Restores the newest step that verifies, moving damaged newer steps aside.

    A step whose files differ from their checksums (flipped, truncated or missing files, a lost
    item) is moved to `<workdir>/checkpoints_damaged/` with a warning that says so, and the next
    older step is tried: earlier steps and the damaged files are all kept. A step that verifies
    but still cannot be restored is an error, not moved: its files are as saved, so the cause
    is elsewhere (usually a config that changed the state's structure).

    Args:
      network_vars, train_state: target trees, as for `restore`.
      check_config: called with (stored config, step) before the arrays are read; it raises to
        refuse resuming (a changed config).

    Returns:
      (step, restored as from `restore`), or (0, None) when no step is left to resume from.
    """
    for step in sorted(self.all_steps(), reverse=True):
      step_dir = self.directory / str(step)
      try:
        verified = verify_checksums(step_dir)
      except CheckpointIntegrityError as e:
        self._manager.close()
        moved = move_aside(step_dir)
        self._manager = self._open()  # it lists the steps once, when opened
        older = self.all_steps()
        logger.warning("%s. Moved it to %s (kept for inspection, not deleted); %s",
                       str(e).rstrip("."), moved, f"resuming from step {older[-1]} instead."
                       if older else "no older step is left: training starts from the beginning.")
        continue
      try:
        if check_config is not None:
          check_config(self.read_config(step), step)
        return step, self.restore(step, network_vars=network_vars, train_state=train_state,
                                  verify=False)
      except (ValueError, KeyError, OSError) as e:
        if isinstance(e, ConfigMismatchError):
          raise
        state = ("its files match the checksums recorded at save time" if verified else
                 "it has no checksums to verify its files")
        raise CheckpointIntegrityError(
            f"Cannot resume from {describe_checkpoint(step_dir)}: {state}, but Orbax cannot "
            f"restore it ({type(e).__name__}: {str(e)[:300]}). To fix: if the config changed "
            "the model or optimiser, start a new workdir; if the step is damaged, move "
            f"{step_dir} into {step_dir.parent.parent / DAMAGED_SUBDIR}/ and rerun to resume "
            "from the step before it.") from e
    return 0, None

  def close(self) -> None:
    self._manager.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
