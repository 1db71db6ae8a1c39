"""The project's exception types for bad input: what entry points report as "error:", not a bug.

Every user error raised by spinnet_jax is a `SpinNetInputError`, a `ValueError` so that callers
catching `ValueError` keep working. `cli.user_errors()` catches these (and a few library errors
about files), so an internal `ValueError` is not mistaken for bad input: it shows its traceback.
This module imports nothing of the package, so every module can use it.
"""

from __future__ import annotations


class SpinNetInputError(ValueError):
  """Bad input or setup given by the user (arrays, options, files, configs); the message says
  what is wrong, where, and how to fix it."""


# The short name the package's own modules raise.
InputError = SpinNetInputError


class ShapeError(SpinNetInputError):
  """An array of the wrong shape, dtype or content (NaN, Inf, empty)."""


class ScaleError(SpinNetInputError):
  """A cloud whose units do not fit the preset's support radius."""


class OptionError(SpinNetInputError):
  """An argument or option value outside what is accepted (batch_size, precision, preset...)."""


class RegistrationError(RuntimeError):
  """Registration found no transform: too few matches, no consensus among them, or a consensus
  that leaves the transform undetermined (correspondences on a line). Not a `ValueError`: the
  input was valid, the data did not register; the message says what to try."""
