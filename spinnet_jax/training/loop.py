"""The SpinNet train loop: pure jitted steps over (params, batch stats, optimiser state).

The network is an NNX module, but the steps see only pytrees: `nnx.split` gives a train-mode and
an eval-mode graph definition, and each step merges, runs and splits again. As in the published
trainer, anchors and positives go through the network in two separate calls, so each gets its own
BatchNorm batch statistics and the running averages are updated twice per step. Data parallelism:
the batch is sharded over a one-axis `Mesh` of every device ('data'), the state replicated; XLA
turns the BatchNorm and loss reductions into all-reduces. Multi-host: call
`jax.distributed.initialize()` before `train_and_evaluate`; each process then builds and feeds
its own rows of every global batch (`jax.make_array_from_process_local_data`).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from spinnet_jax.descriptor import checkpoints
from spinnet_jax.descriptor import initialisation
from spinnet_jax.descriptor import network as network_lib
from spinnet_jax.descriptor import presets
from spinnet_jax.descriptor import spatial_transformer
from spinnet_jax.errors import InputError
from spinnet_jax.training import data as data_lib
from spinnet_jax.training.inputs import build_batches, preset_from_config, training_duration
from spinnet_jax.training import losses, optim
from spinnet_jax.training import resume as resume_lib

logger = logging.getLogger(__name__)

State = dict[str, Any]
METRICS_FILE = "metrics.jsonl"


def initial_network(config: ml_collections.ConfigDict) -> network_lib.SpinNet:
  """A random SpinNet (seeded), or the weights named by `config.init_from`."""
  network = initialisation.random_spinnet(config.seed)
  if config.init_from:
    from spinnet_jax.descriptor import model as model_lib  # pylint: disable=g-import-not-at-top
    model = model_lib.load_pretrained(config.init_from)
    checkpoints.load_network_variables(network, checkpoints.network_variables(model.network))
    logger.info("Fine-tuning from %s.", model.source)
  return network


def _volumes(batch, preset, mesh: jax.sharding.Mesh | None = None):
  """Anchor and positive volumes; with a `mesh`, each device builds those of its own rows.

  The spatial transformer is a per-patch `lax.map` without parameters. Left to GSPMD, the
  sharded batch entering that loop was all-gathered and every device transformed the whole
  global batch (seen in the compiled HLO); `shard_map` keeps each device on its slice.
  """
  def build(b):
    anchors = spatial_transformer.cylindrical_volume_from_offsets(
        b["anchor_offsets"], b["anchor_keypoints"], preset)
    positives = spatial_transformer.cylindrical_volume_from_offsets(
        b["positive_offsets"], b["positive_keypoints"], preset)
    return anchors, positives

  if mesh is None or mesh.size == 1:
    return build(batch)
  rows = PartitionSpec("data")
  return jax.shard_map(build, mesh=mesh, in_specs=(rows,), out_specs=(rows, rows))(batch)


def make_gradient_fn(graphdef, preset: presets.Preset, loss_config,
                     mesh: jax.sharding.Mesh | None = None) -> Callable:
  """`(params, batch_stats, batch) -> (loss, metrics, new batch stats, gradients)`.

  What one training step computes before the optimiser: both forward calls (train-mode
  `graphdef`), the loss and its gradient. `make_train_step` applies the optimiser to it (and
  returns the gradient with `return_gradients`, which benchmarks/training/train_step_parity.py
  reads).
  """
  margins = dict(positive_margin=loss_config.positive_margin,
                 negative_margin=loss_config.negative_margin)

  def gradients(params, batch_stats, batch):
    anchor_volumes, positive_volumes = _volumes(batch, preset, mesh)

    def loss_fn(params):
      network = nnx.merge(graphdef, params, batch_stats)
      anchors = network(anchor_volumes)
      positives = network(positive_volumes)
      loss, metrics = losses.hardest_contrastive_loss(anchors, positives, **margins)
      return loss, (metrics, nnx.to_pure_dict(nnx.state(network, nnx.BatchStat)))

    (loss, (metrics, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    return loss, metrics, new_stats, grads

  return gradients


def make_train_step(graphdef, preset: presets.Preset, optim_config: ml_collections.ConfigDict,
                    loss_config, mesh: jax.sharding.Mesh | None = None,
                    return_gradients: bool = False
                    ) -> Callable[[State, dict, dict], tuple[State, dict]]:
  """The pure train step `(state, batch, schedule) -> (state, metrics)`; `graphdef` in train mode.

  `schedule`: `optim.schedule_inputs` (the learning rate, its decay and the epoch length), an
  input rather than a constant, so one compiled step serves every rate and epoch length.
  `optim_config`'s Adam settings and schedule kind are part of the program. `mesh`: the one-axis
  ('data') mesh the batch is sharded over, if any (see `_volumes`). `return_gradients`: the
  metrics also hold the gradient the optimiser took (`metrics["gradients"]`, the parameters'
  tree), for checks against another trainer's step from the one program.
  """
  gradients = make_gradient_fn(graphdef, preset, loss_config, mesh)

  def train_step(state: State, batch: dict, schedule_inputs: dict) -> tuple[State, dict]:
    schedule = optim.schedule_from_inputs(optim_config.schedule, schedule_inputs)
    optimizer = optim.make_optimizer(optim_config, schedule=schedule)
    loss, metrics, batch_stats, grads = gradients(state["params"], state["batch_stats"], batch)
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    params = optax.apply_updates(state["params"], updates)
    metrics = dict(metrics, loss=loss, grad_norm=optax.tree.norm(grads),
                   learning_rate=schedule(state["step"]))
    if return_gradients:
      metrics["gradients"] = grads
    return dict(params=params, batch_stats=batch_stats, opt_state=opt_state,
                step=state["step"] + 1), metrics

  return train_step


def make_eval_step(graphdef, preset: presets.Preset, loss_config,
                   mesh: jax.sharding.Mesh | None = None) -> Callable:
  """`(params, batch_stats, batch) -> metrics` with BatchNorm on its running averages."""

  def eval_step(params, batch_stats, batch):
    anchor_volumes, positive_volumes = _volumes(batch, preset, mesh)
    network = nnx.merge(graphdef, params, batch_stats)
    loss, metrics = losses.hardest_contrastive_loss(
        network(anchor_volumes), network(positive_volumes),
        positive_margin=loss_config.positive_margin, negative_margin=loss_config.negative_margin)
    return dict(metrics, loss=loss)

  return eval_step


class _BoundStep:
  """The jitted train step with this run's schedule inputs bound: `(state, batch)`."""

  def __init__(self, jitted: Callable, schedule_inputs: dict):
    self._jitted = jitted
    self.schedule_inputs = schedule_inputs

  def __call__(self, state: State, batch: dict) -> tuple[State, dict]:
    return self._jitted(state, batch, self.schedule_inputs)

  def lower(self, state: State, batch: dict) -> jax.stages.Lowered:
    return self._jitted.lower(state, batch, self.schedule_inputs)


class Trainer:
  """Holds the compiled steps, the mesh and the state of one run; `train_and_evaluate` drives it.

  `return_gradients`: each train step's metrics also hold the gradient it applied
  (`make_train_step`; benchmarks/training/train_step_parity.py reads step 0's).
  """

  def __init__(self, config: ml_collections.ConfigDict, steps_per_epoch: int,
               devices=None, return_gradients: bool = False):
    self.config = config
    self.preset = preset_from_config(config)
    devices = list(devices if devices is not None else jax.devices())
    if config.batch_size % len(devices):
      raise InputError(f"batch_size {config.batch_size} must be divisible by the {len(devices)} "
                       "devices the batch is sharded over.")
    self.mesh = jax.sharding.Mesh(np.array(devices), ("data",))
    self.replicated = NamedSharding(self.mesh, PartitionSpec())
    self.sharded = NamedSharding(self.mesh, PartitionSpec("data"))
    network = initial_network(config)
    network.train()
    train_graphdef, _, _ = nnx.split(network, nnx.Param, nnx.BatchStat)
    network.eval()
    eval_graphdef, _, _ = nnx.split(network, nnx.Param, nnx.BatchStat)
    if config.freeze_batch_stats:
      # The network has no dropout, so "train mode with frozen BatchNorm" is the eval graph:
      # running averages normalise, and the step returns them unchanged.
      train_graphdef = eval_graphdef
      logger.info("BatchNorm statistics are frozen (config.freeze_batch_stats).")
    variables = checkpoints.network_variables(network)
    self.schedule = optim.learning_rate_schedule(config.optim, steps_per_epoch)
    optimizer = optim.make_optimizer(config.optim, schedule=self.schedule)
    state = dict(params=variables["params"], batch_stats=variables["batch_stats"],
                 opt_state=optimizer.init(variables["params"]), step=jnp.zeros((), jnp.int32))
    # Copies: the step donates its input buffers, which may otherwise be shared with the module
    # (or with a cached pretrained model that `init_from` copied from).
    self.state = jax.device_put(jax.tree.map(lambda x: jnp.array(x, copy=True), state),
                                self.replicated)
    self.train_step = _BoundStep(jax.jit(
        make_train_step(train_graphdef, self.preset, config.optim, config.loss, self.mesh,
                        return_gradients),
        in_shardings=(self.replicated, self.sharded, self.replicated),
        out_shardings=(self.replicated, self.replicated), donate_argnums=(0,)),
        jax.device_put(optim.schedule_inputs(config.optim, steps_per_epoch), self.replicated))
    self.eval_step = jax.jit(make_eval_step(eval_graphdef, self.preset, config.loss, self.mesh),
                             in_shardings=(self.replicated, self.replicated, self.sharded),
                             out_shardings=self.replicated)

  def local_rows(self) -> slice:
    """This process's rows of every global batch."""
    per_process = self.config.batch_size // jax.process_count()
    return slice(jax.process_index() * per_process, (jax.process_index() + 1) * per_process)

  def device_batch(self, local_batch: dict) -> dict:
    return {k: jax.make_array_from_process_local_data(self.sharded, v)
            for k, v in local_batch.items()}

  def network_vars(self, state: State | None = None) -> dict:
    state = self.state if state is None else state
    return {"params": state["params"], "batch_stats": state["batch_stats"]}

  def evaluate(self, batches: list[dict]) -> dict[str, float]:
    """Mean validation metrics over fixed batches (BatchNorm on running averages)."""
    values = [jax.device_get(self.eval_step(self.state["params"], self.state["batch_stats"],
                                            batch)) for batch in batches]
    return {f"val_{k}": float(np.mean([v[k] for v in values])) for k in values[0]}


def _config_json(config: ml_collections.ConfigDict) -> dict:
  return json.loads(config.to_json_best_effort())


def _check_finite(step: int, metrics: dict, checkpoint_dir: pathlib.Path, last_saved) -> None:
  bad = {k: float(metrics[k]) for k in ("loss", "grad_norm") if not np.isfinite(metrics[k])}
  if bad:
    raise FloatingPointError(
        f"Training diverged at step {step}: {bad} is not finite. The last good checkpoint is "
        f"step {last_saved} in {checkpoint_dir}; lower --config.optim.learning_rate or check the "
        "data, then rerun the same command to resume from it.")


def _data_summary(manifest: dict) -> str:
  if "num_pairs" in manifest:
    return f"{manifest['num_pairs']} pairs ({manifest['dataset']})"
  return f"{manifest['num_patches']} patches in {manifest['files']} files ({manifest['dataset']})"


def train_and_evaluate(config: ml_collections.ConfigDict, workdir) -> dict[str, Any]:
  """Trains SpinNet as `config` says, checkpointing into `workdir` and resuming from it.

  Args:
    config: a training config (see `spinnet_jax.training.defaults.default_config`).
    workdir: the run's folder: `checkpoints/` (Orbax) and `metrics.jsonl`.

  Returns:
    A summary: first and last training loss, final validation metrics, steps, best step.
  """
  workdir = pathlib.Path(workdir)
  preset = preset_from_config(config)
  # Everything that can fail on bad input happens before the workdir is touched.
  train_batches, val_batches, manifest = build_batches(config, preset)
  d = config.data
  duration = training_duration(config, train_batches.steps_per_epoch)
  logger.info("Training data: %s (%d steps per epoch); validation: %s; %d steps in all on %d "
               "device(s), global batch %d.", _data_summary(manifest["train"]),
               duration.steps_per_epoch, _data_summary(manifest["val"]), duration.total_steps,
               jax.device_count(), config.batch_size)
  logger.info("Learning rate: %s", optim.describe_schedule(
      config.optim, -(-duration.total_steps // duration.steps_per_epoch)))
  trainer = Trainer(config, duration.steps_per_epoch)
  rows = trainer.local_rows()
  num_val = config.eval.num_batches if config.eval.num_batches > 0 else val_batches.steps_per_epoch
  val_data = [trainer.device_batch(val_batches.batch(i, rows)) for i in range(num_val)]

  workdir.mkdir(parents=True, exist_ok=True)
  metrics_path = workdir / METRICS_FILE
  manager = checkpoints.TrainCheckpoints(workdir, keep_last=config.keep_checkpoints)
  try:
    start, restored = manager.restore_latest(
        network_vars=trainer.network_vars(),
        train_state={"opt_state": trainer.state["opt_state"], "step": trainer.state["step"]},
        check_config=lambda stored, step: resume_lib.check_resumed_config(
            stored, _config_json(config), workdir, step))
    if start:
      # The pairs themselves, wherever data.root now points (what the checkpoints save from here).
      manifest = resume_lib.check_resumed_data(
          restored["manifest"], manifest, stored_root=restored["config"].get("data", {}).get(
              "root", ""), root=d.root, allow=config.get("resume_on_other_data", False),
          workdir=workdir, step=start)
  except Exception:
    manager.close()
    raise
  if start:
    trainer.state = dict(restored["network_vars"], **restored["train_state"])
    logger.warning("Resuming from step %d of %d in %s (data position %s).", start,
                    duration.total_steps, manager.directory, restored["data_position"])
  if jax.process_index() == 0:
    resume_lib.trim_metrics(metrics_path, start)
  if start >= duration.total_steps:
    logger.warning("The run in %s is already complete (%d steps).", workdir, start)
  source = f"trained with {config.name} config in {workdir.absolute()}"

  def save(step: int, val_metrics: dict | None) -> None:
    """A checkpoint; one with validation metrics may be chosen as the best."""
    manager.save(step, network_vars=trainer.network_vars(),
                 train_state={"opt_state": trainer.state["opt_state"],
                              "step": trainer.state["step"]},
                 preset=preset, source=source,
                 # Every batch and its random draws are a function of (seed, step): this is
                 # the whole data position and RNG state.
                 data_position={"step": step, "epoch": step // duration.steps_per_epoch,
                                "seed": config.seed},
                 config=_config_json(config), manifest=manifest,
                 metrics=None if val_metrics is None else
                 {checkpoints.VALIDATION_METRIC: val_metrics["val_loss"]})

  summary: dict[str, Any] = {"start_step": start, "train_losses": []}
  prefetch = data_lib.Prefetcher(lambda s: train_batches.batch(s, rows), start,
                                 duration.total_steps, depth=d.prefetch)
  window, pending, last_saved = [], None, start or None
  tick, tick_step = time.time(), start

  def flush():
    """Checks and records the metrics of the step dispatched last (one step behind the device)."""
    nonlocal pending
    if pending is not None:
      step, metrics = pending[0], jax.device_get(pending[1])  # waits for that step
      _check_finite(step, metrics, manager.directory, last_saved)
      window.append(metrics)
      pending = None

  try:
    # One metrics log per run: in a multi-process run process 0 writes it (every process holds
    # the same replicated metrics), the others write nothing.
    log_path = metrics_path if jax.process_index() == 0 else os.devnull
    with open(log_path, "a") as log_file:
      for step, batch in prefetch:
        if step == start:
          logger.info("Compiling the train step (first step of this run)...")
        trainer.state, metrics = trainer.train_step(trainer.state, trainer.device_batch(batch))
        flush()
        done = step + 1  # optimiser steps taken: the number logs and checkpoints use
        pending = (done, metrics)
        if done % duration.log_every == 0 or done == duration.total_steps or done == start + 1:
          flush()
          means = {k: float(np.mean([m[k] for m in window])) for k in window[0]}
          rate = (done - tick_step) / max(time.time() - tick, 1e-9)
          if done == start + 1:
            # This step includes compilation: its rate says nothing about the steps to come.
            pace = f"compiled and ran in {time.time() - tick:.0f} s; ETA from the next log line"
          else:
            pace = f"{rate:.2f} steps/s, ETA {(duration.total_steps - done) / max(rate, 1e-9):.0f}s"
          logger.info("step %d/%d loss %.4f acc %.3f lr %.2e grad %.3f | %s", done,
                       duration.total_steps, means["loss"], means["accuracy"],
                       means["learning_rate"], means["grad_norm"], pace)
          log_file.write(json.dumps(dict(step=done, **means, steps_per_second=rate)) + "\n")
          log_file.flush()
          summary["train_losses"].append((done, means["loss"]))
          window, tick, tick_step = [], time.time(), done
        validate = done % duration.eval_every == 0 or done == duration.total_steps
        if validate or done % duration.checkpoint_every == 0:
          flush()
          val_metrics = trainer.evaluate(val_data) if validate else None
          save(done, val_metrics)
          last_saved = done
          if val_metrics is None:
            logger.info("step %d: saved (validation every %d steps).", done, duration.eval_every)
          else:
            logger.info("step %d: validation loss %.4f, hardest-pair accuracy %.3f; saved.", done,
                         val_metrics["val_loss"], val_metrics["val_accuracy"])
            log_file.write(json.dumps(dict(step=done, **val_metrics)) + "\n")
            log_file.flush()
            summary.update(val_metrics)
      flush()
  finally:
    prefetch.close()
    manager.close()
  summary.update(steps=duration.total_steps, best_step=checkpoints.best_step(workdir)
                 if (workdir / checkpoints.CHECKPOINT_SUBDIR).is_dir() else None)
  return summary
