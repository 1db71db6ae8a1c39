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
  if config.schedule not in SCHEDULES:
    raise InputError(f"Unknown learning-rate schedule {config.schedule!r}; choose one of "
                     f"{SCHEDULES}.")
  if steps_per_epoch < 1 or config.decay_every_epochs < 1:
    raise InputError(f"steps_per_epoch ({steps_per_epoch}) and decay_every_epochs "
                     f"({config.decay_every_epochs}) must be >= 1.")

  def schedule(step):
    epoch = jnp.asarray(step) // steps_per_epoch
    count = decay_count(epoch, config.decay_every_epochs, config.schedule)
    return jnp.asarray(config.learning_rate, jnp.float32) * jnp.asarray(
        config.decay_factor, jnp.float32) ** count.astype(jnp.float32)

  return schedule


def make_optimizer(config: ml_collections.ConfigDict,
                   steps_per_epoch: int) -> optax.GradientTransformation:
  """torch-style Adam(lr, betas, eps, weight_decay) with the configured step decay."""
  return optax.chain(
      optax.add_decayed_weights(config.weight_decay),
      optax.scale_by_adam(b1=config.b1, b2=config.b2, eps=config.eps),
      optax.scale_by_learning_rate(learning_rate_schedule(config, steps_per_epoch)),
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
