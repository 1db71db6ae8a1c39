"""Orbax checkpoints of SpinNet models and of training runs (the only module importing orbax).

A *model directory* holds two Orbax items: `model` (the network's parameters and BatchNorm running
statistics as plain nested dicts of arrays) and `metadata` (JSON: the preset the weights go with
and where they came from). `save_model` writes one; `restore_model` reads one back as a
`SpinNetModel`. A *training workdir* keeps a `CheckpointManager` under `<workdir>/checkpoints/`
whose every step directory is a model directory plus the training items (optimizer state, step,
RNG, data position, config, data manifest), so `restore_model(workdir)` can load the step with the
lowest validation loss directly and `TrainCheckpoints` can resume a run exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from spinnet_jax import presets

MODEL_ITEM = "model"
METADATA_ITEM = "metadata"
TRAIN_ITEM = "train_state"
DATA_ITEM = "data"
CONFIG_ITEM = "config"
MANIFEST_ITEM = "manifest"
CHECKPOINT_SUBDIR = "checkpoints"
VALIDATION_METRIC = "val_loss"
_FORMAT = "spinnet_jax.model/1"

PathLike = str | os.PathLike


class _OrbaxBelow(logging.Filter):
  """Drops orbax's absl log records below `level` (it logs every file operation at INFO)."""

  def __init__(self, level: int):
    super().__init__()
    self.level = level

  def filter(self, record: logging.LogRecord) -> bool:
    return record.levelno >= self.level or f"{os.sep}orbax{os.sep}" not in record.pathname


logging.getLogger("absl").addFilter(_OrbaxBelow(logging.WARNING))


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
      raise ValueError(f"Checkpoint {name} do not fit this SpinNet network ({e}); was it written "
                       "by another version of the architecture?") from e
    nnx.update(network, state)


def _metadata(preset: presets.Preset, source: str) -> dict[str, Any]:
  return {"format": _FORMAT, "preset": dataclasses.asdict(preset), "source": source}


def _preset_from_metadata(metadata: Mapping[str, Any], where: pathlib.Path) -> presets.Preset:
  if metadata.get("format") != _FORMAT:
    raise ValueError(f"{where} has metadata of format {metadata.get('format')!r}; expected "
                     f"{_FORMAT!r} (written by spinnet_jax.checkpoints.save_model).")
  try:
    return presets.Preset(**metadata["preset"])
  except TypeError as e:
    raise ValueError(f"{where}: the stored preset {metadata['preset']} does not match "
                     f"spinnet_jax.presets.Preset ({e}).") from e


def save_model(model, directory: PathLike, *, overwrite: bool = False) -> pathlib.Path:
  """Saves a `SpinNetModel` (parameters, batch statistics and preset) as an Orbax checkpoint.

  Args:
    model: a `spinnet_jax.model.SpinNetModel`.
    directory: where to write; it must not exist yet unless `overwrite`.
    overwrite: replace an existing checkpoint at `directory`.

  Returns:
    The absolute directory written, loadable with `restore_model` or `load_pretrained`.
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
  return directory


def _is_model_directory(path: pathlib.Path) -> bool:
  return (path / MODEL_ITEM).is_dir() and (path / METADATA_ITEM).is_dir()


def _step_dirs(checkpoint_dir: pathlib.Path) -> list[int]:
  if not checkpoint_dir.is_dir():
    return []
  return sorted(int(p.name) for p in checkpoint_dir.iterdir()
                if p.name.isdigit() and _is_model_directory(p))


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
  # A read-only manager warns that it is read-only: expected here.
  quiet = _OrbaxBelow(logging.ERROR)
  logging.getLogger("absl").addFilter(quiet)
  manager = ocp.CheckpointManager(checkpoint_dir, options=ocp.CheckpointManagerOptions(
      read_only=True, create=False))
  try:
    losses = {}
    for step in steps:
      metrics = manager.metrics(step)
      if metrics and VALIDATION_METRIC in metrics:
        losses[step] = float(metrics[VALIDATION_METRIC])
  finally:
    manager.close()
    logging.getLogger("absl").removeFilter(quiet)
  if not losses:
    logging.warning("No checkpoint in %s has a %s; using the latest step %d.", checkpoint_dir,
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
    logging.info("Loading step %d (lowest %s) of the training run in %s.", step,
                 VALIDATION_METRIC, workdir)
    return workdir / CHECKPOINT_SUBDIR / str(step)
  contents = sorted(p.name for p in path.iterdir())[:10] if path.is_dir() else "not a folder"
  raise ValueError(
      f"{path} is not a SpinNet checkpoint. Expected either a model directory written by "
      f"save_model (sub-folders {MODEL_ITEM}/ and {METADATA_ITEM}/) or a training workdir "
      f"(sub-folder {CHECKPOINT_SUBDIR}/<step>/); found: {contents}.")


def restore_model(path: PathLike):
  """Loads a `SpinNetModel` from a model directory or a training workdir.

  Args:
    path: a directory written by `save_model`; or a training workdir (or its `checkpoints/`
      folder), in which case the checkpoint with the lowest validation loss is loaded; or one
      step folder `<workdir>/checkpoints/<step>`.

  Returns:
    A `SpinNetModel` in inference mode (BatchNorm uses the running averages).
  """
  from spinnet_jax import model as model_lib  # pylint: disable=g-import-not-at-top
  from spinnet_jax import network as network_lib  # pylint: disable=g-import-not-at-top

  directory = resolve_model_directory(path)
  network = network_lib.SpinNet(rngs=nnx.Rngs(0))
  target = jax.tree.map(np.asarray, network_variables(network))
  with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
    try:
      restored = checkpointer.restore(directory, ocp.args.Composite(**{
          MODEL_ITEM: ocp.args.StandardRestore(target),
          METADATA_ITEM: ocp.args.JsonRestore(),
      }))
    except (ValueError, KeyError) as e:
      raise ValueError(f"Could not restore the SpinNet variables from {directory}: {e}") from e
  preset = _preset_from_metadata(restored[METADATA_ITEM], directory)
  load_network_variables(network, restored[MODEL_ITEM])
  network.eval()
  return model_lib.SpinNetModel(network=network, preset=preset,
                                source=f"{restored[METADATA_ITEM]['source']} via {directory}")


class TrainCheckpoints:
  """A training workdir's checkpoints: periodic saves, the last few and the best kept.

  Every step folder holds the model items (so `restore_model` reads it), the training state
  (optimizer state, step, RNG), the data position, the config and the data manifest.
  """

  def __init__(self, workdir: PathLike, *, keep_last: int = 3):
    self.directory = pathlib.Path(workdir).absolute() / CHECKPOINT_SUBDIR
    policy = ocp.checkpoint_managers.AnyPreservationPolicy([
        ocp.checkpoint_managers.LatestN(n=keep_last),
        # reverse=True sorts by descending loss; BestN keeps the tail, the lowest loss.
        ocp.checkpoint_managers.BestN(get_metric_fn=lambda m: m[VALIDATION_METRIC],
                                      reverse=True, n=1, keep_checkpoints_without_metrics=False),
    ])
    self._manager = ocp.CheckpointManager(
        self.directory,
        options=ocp.CheckpointManagerOptions(
            preservation_policy=policy, best_fn=lambda m: m[VALIDATION_METRIC],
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
    """Saves one step (atomically: a half-written step is never listed)."""
    self._manager.save(step, args=ocp.args.Composite(**{
        MODEL_ITEM: ocp.args.StandardSave(dict(network_vars)),
        METADATA_ITEM: ocp.args.JsonSave(_metadata(preset, source)),
        TRAIN_ITEM: ocp.args.StandardSave(dict(train_state)),
        DATA_ITEM: ocp.args.JsonSave(dict(data_position)),
        CONFIG_ITEM: ocp.args.JsonSave(dict(config)),
        MANIFEST_ITEM: ocp.args.JsonSave(dict(manifest)),
    }), metrics=None if metrics is None else {k: float(v) for k, v in metrics.items()},
        force=True)
    self._manager.wait_until_finished()

  def restore(self, step: int, *, network_vars: Any, train_state: Any) -> dict[str, Any]:
    """Restores a step into the given target trees (their shapes, dtypes and shardings).

    Returns:
      A dict with keys 'network_vars', 'train_state', 'data_position', 'config', 'manifest'.
    """
    steps = self.all_steps()
    if step not in steps:
      raise FileNotFoundError(f"No checkpoint step {step} in {self.directory}; steps that exist: "
                              f"{steps}.")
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

  def close(self) -> None:
    self._manager.close()

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
