"""The published optimiser: Adam with L2 weight decay added to the gradient, and step decay.

torch's `Adam(weight_decay=1e-6)` adds `weight_decay * param` to the gradient *before* the Adam
moments (it is not AdamW), so the optax chain is `add_decayed_weights` then `scale_by_adam`. The
published trainer calls `ExponentialLR(gamma=0.5).step()` after every epoch e with
e % interval == 0, i.e. after epochs 0, 5, 10, 15 (3DMatch): epoch 0 runs at the base rate,
epochs 1-5 at half of it, 6-10 at a quarter... That is the `reference` schedule; `staircase` is
the plain alternative (halved at epochs 5, 10, 15).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from spinnet_jax.errors import InputError

SCHEDULES = ("reference", "staircase", "constant")


def decay_count(epoch, interval: int, kind: str):
  """How many times the rate has been multiplied by the decay factor when `epoch` starts."""
  if kind == "reference":
    # Scheduler stepped after epochs 0, interval, 2 interval, ...: epoch e >= 1 has seen
    # floor((e - 1) / interval) + 1 steps.
    return jnp.where(epoch >= 1, (epoch - 1) // interval + 1, 0)
  if kind == "staircase":
    return epoch // interval
  if kind == "constant":
    return jnp.zeros_like(epoch)
  raise InputError(f"Unknown learning-rate schedule {kind!r}; choose one of {SCHEDULES}.")


def schedule_inputs(config: ml_collections.ConfigDict, steps_per_epoch: int) -> dict:
  """The numbers of the learning-rate schedule, as arrays: inputs of the compiled train step.

  The train step reads its learning rate from these rather than from constants, so a run with
  another rate, decay or epoch length (a sweep, a resume on other data, an edited config) runs
  the program already compiled (or in the persistent cache) instead of compiling its own. The
  schedule's kind stays a part of the program (`schedule_from_inputs`).

  Args:
    config: the `optim` block of a config (`learning_rate`, `schedule`, `decay_factor`,
      `decay_every_epochs`).
    steps_per_epoch: optimiser steps in one epoch.

  Returns:
    {"learning_rate", "decay_factor": float32 scalars; "steps_per_epoch", "decay_every_epochs":
    int32 scalars}.
  """
  if config.schedule not in SCHEDULES:
    raise InputError(f"Unknown learning-rate schedule {config.schedule!r}; choose one of "
                     f"{SCHEDULES}.")
  if steps_per_epoch < 1 or config.decay_every_epochs < 1:
    raise InputError(f"steps_per_epoch ({steps_per_epoch}) and decay_every_epochs "
                     f"({config.decay_every_epochs}) must be >= 1.")
  return dict(learning_rate=np.float32(config.learning_rate),
              decay_factor=np.float32(config.decay_factor),
              steps_per_epoch=np.int32(steps_per_epoch),
              decay_every_epochs=np.int32(config.decay_every_epochs))


def schedule_from_inputs(kind: str, inputs: dict) -> Callable[[jax.Array], jax.Array]:
  """The schedule of `kind` ('reference' | 'staircase' | 'constant') over `schedule_inputs`'
  numbers, concrete or traced: step -> learning rate (float32)."""
  if kind not in SCHEDULES:
    raise InputError(f"Unknown learning-rate schedule {kind!r}; choose one of {SCHEDULES}.")

  def schedule(step):
    epoch = jnp.asarray(step) // inputs["steps_per_epoch"]
    count = decay_count(epoch, inputs["decay_every_epochs"], kind)
    return jnp.asarray(inputs["learning_rate"], jnp.float32) * jnp.asarray(
        inputs["decay_factor"], jnp.float32) ** count.astype(jnp.float32)

  return schedule


def learning_rate_schedule(config: ml_collections.ConfigDict,
                           steps_per_epoch: int) -> Callable[[jax.Array], jax.Array]:
  """The learning rate at each optimiser step (`config` is the `optim` block of a config).

  Args:
    config: with `learning_rate`, `schedule` ('reference' | 'staircase' | 'constant'),
      `decay_factor` and `decay_every_epochs`.
    steps_per_epoch: optimiser steps in one epoch.

  Returns:
    An optax schedule: step -> learning rate (float32).
  """
  return schedule_from_inputs(config.schedule, schedule_inputs(config, steps_per_epoch))


def make_optimizer(config: ml_collections.ConfigDict, steps_per_epoch: int | None = None, *,
                   schedule: Callable[[jax.Array], jax.Array] | None = None
                   ) -> optax.GradientTransformation:
  """torch-style Adam(lr, betas, eps, weight_decay) with the configured step decay.

  `schedule` (for instance `schedule_from_inputs` over traced inputs) replaces the one
  `steps_per_epoch` gives; the optimiser state has the same structure either way.
  """
  if schedule is None:
    if steps_per_epoch is None:
      raise TypeError("make_optimizer needs steps_per_epoch or a schedule.")
    schedule = learning_rate_schedule(config, steps_per_epoch)
  return optax.chain(
      optax.add_decayed_weights(config.weight_decay),
      optax.scale_by_adam(b1=config.b1, b2=config.b2, eps=config.eps),
      optax.scale_by_learning_rate(schedule),
  )


def describe_schedule(config: ml_collections.ConfigDict, num_epochs: int) -> str:
  """One line per run of epochs sharing a learning rate, e.g. 'epochs 1-5: 5.000e-04'."""
  schedule = learning_rate_schedule(config, steps_per_epoch=1)
  rates = [float(schedule(epoch)) for epoch in range(num_epochs)]
  lines, start = [], 0
  for epoch in range(1, num_epochs + 1):
    if epoch == num_epochs or rates[epoch] != rates[start]:
      span = f"epoch {start}" if epoch - 1 == start else f"epochs {start}-{epoch - 1}"
      lines.append(f"{span}: {rates[start]:.3e}")
      start = epoch
  return f"{config.schedule} schedule over {num_epochs} epochs: " + "; ".join(lines)
