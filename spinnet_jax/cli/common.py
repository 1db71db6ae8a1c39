"""What every entry point shares: quiet start-up, plain log lines, one-line user errors, units.

`spinnet-register`, `spinnet-describe`, `train.py` and `evaluate.py` call these at start-up; they
change process-wide logging, which is why only entry points use them. Nothing here acts at
import, and nothing here imports JAX or open3d: a command parses and checks its arguments
before it pays for them.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import sys
import traceback
from typing import Optional, Sequence

from spinnet_jax.errors import InputError

# The network's precisions, as `spinnet_jax.descriptor.network.PRECISIONS` names them (that module
# imports JAX, which a command line is parsed without; tests/cli/test_startup.py keeps the two
# equal).
PRECISIONS = ("float32", "bfloat16")
# How the entry points' --precision is documented (spinnet-register here, evaluate.py).
PRECISION_HELP = ("float32 (default; parity with the published model) or bfloat16 (opt-in, "
                  "for GPUs' tensor cores; not faster on CPU; descriptors within cosine ~0.9999 "
                  "of float32's; docs/speed.md has the measured cost)")


def quiet_startup_noise() -> None:
  """Drops start-up and file-operation lines a user mistakes for errors; for entry points only.

  JAX logs "Unable to initialize backend 'tpu'" when it probes the TPU plugin on a machine without
  one, and matplotlib logs that it is building its font cache on first use. Only those exact
  messages are filtered, so a GPU (or a failing GPU plugin, which raises) is never hidden. Orbax
  logs every file operation at INFO through absl's logger; its records below WARNING are dropped.
  These filters are process-wide, which is why the library never installs them itself.
  """

  def tpu_probe(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("Unable to initialize backend 'tpu'")

  def font_cache(record: logging.LogRecord) -> bool:
    return "building the font cache" not in record.getMessage()

  def orbax_below_warning(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or f"{os.sep}orbax{os.sep}" not in record.pathname

  logging.getLogger("jax._src.xla_bridge").addFilter(tpu_probe)
  logging.getLogger("matplotlib.font_manager").addFilter(font_cache)
  logging.getLogger("absl").addFilter(orbax_below_warning)


def user_errors() -> tuple[type[BaseException], ...]:
  """Exceptions that mean bad input or setup (a file, a folder, the weights), not a bug.

  The project's own `SpinNetInputError` (every input check raises one; the file-format errors
  `io.PointCloudError`, `CheckpointFormatError`, ... are kinds of it), a missing or unreadable
  file or folder, and weights that cannot be fetched. Not `ValueError` as such: one raised from
  inside the library is a bug, and shows its traceback.
  """
  from spinnet_jax.weights import released  # pylint: disable=g-import-not-at-top
  return (InputError, FileNotFoundError, PermissionError, IsADirectoryError,
          NotADirectoryError, released.WeightsUnavailableError)


# The log line entry points print: `12:10:33 INFO message` (absl's own format only with --verbose).
LOG_FORMAT = "%(asctime)s %(levelname)s %(message)s"
LOG_DATE_FORMAT = "%H:%M:%S"


def plain_log_lines(verbose: bool) -> None:
  """Logs as `time level message` lines; absl's format (and JAX's INFO chatter) with `verbose`.

  For entry points only: it changes the process's handlers. Under absl (`app.run` installed its
  handler on the root logger) the absl handler gets the plain format; otherwise a stderr handler
  is installed on the root logger.
  """
  from absl import logging as absl_logging  # pylint: disable=g-import-not-at-top
  root = logging.getLogger()
  absl_handler = absl_logging.get_absl_handler()
  under_absl = absl_handler in root.handlers
  if under_absl:
    if not verbose:
      absl_handler.setFormatter(logging.Formatter(LOG_FORMAT, LOG_DATE_FORMAT))
  else:
    logging.basicConfig(format=LOG_FORMAT, datefmt=LOG_DATE_FORMAT)
  root.setLevel(logging.DEBUG if verbose else logging.INFO)
  if not verbose:
    # jax/orbax chatter at INFO is not for a command-line user; an absl app logs its own progress
    # through the "absl" logger (orbax's INFO lines there are dropped by quiet_startup_noise).
    for name in ("jax", "orbax") if under_absl else ("jax", "absl", "orbax"):
      logging.getLogger(name).setLevel(logging.WARNING)


def one_line(error: BaseException) -> str:
  """An exception's message on one line (ml_collections' messages hold escaped newlines)."""
  text = str(error)
  if "\\n" in text or "\\'" in text:
    text = text.encode("utf-8", "backslashreplace").decode("unicode_escape")
  text = " ".join(text.split())
  if len(text) > 1 and text[0] == text[-1] and text[0] in "'\"":
    text = text[1:-1]  # a KeyError's repr
  return text


def absl_flags_parser(prog: str, check=None):
  """An `app.run(flags_parser=...)` that turns any command-line error into one `error:` line.

  absl's own parser ends a bad flag with "FATAL Flags parsing error" and exit 1, and a config
  override it cannot apply (`--config.batch_sise=8`) with a traceback. Here each is one line
  `prog: error: ...` on stderr and exit 2, as for every other bad input. `check()`, if given,
  runs after parsing (e.g. to load a config file, which ml_collections defers) and may raise.
  """

  def parse(argv):
    from absl import flags  # pylint: disable=g-import-not-at-top
    try:
      rest = flags.FLAGS(argv)
      if check is not None:
        check()
      return rest
    except (flags.Error, AttributeError, KeyError, TypeError, ValueError, OSError) as e:
      print(f"{prog}: error: {_flag_error_text(e, argv)} (see {prog} --help)", file=sys.stderr)
      sys.exit(2)

  return parse


def _flag_error_text(error: BaseException, argv) -> str:
  text = one_line(error)
  if isinstance(error, (AttributeError, KeyError)):
    # ml_collections names the field but not the flag: find the override that holds it.
    for arg in argv[1:]:
      name = arg.lstrip("-").split("=")[0]
      if "." in name and name.rsplit(".", 1)[-1] in text:
        return f"--{name}: no such config field ({text})"
  return text


def report_user_error(prog: str, error: BaseException, verbose: bool) -> None:
  """Prints `prog: error: message` on stderr (with the traceback when `verbose`)."""
  if verbose:
    traceback.print_exception(error)
  print(f"{prog}: error: {error}", file=sys.stderr)
  if not verbose:
    print(f"{prog}: rerun with --verbose for the traceback.", file=sys.stderr)


def add_unit_arguments(parser: argparse.ArgumentParser, converted: str) -> None:
  """--units NAME or --scale FACTOR (not both): the unit of the files a command reads.

  `converted` says what the factor multiplies besides the clouds (for the --help text).
  """
  from spinnet_jax.storage import io  # pylint: disable=g-import-not-at-top  (numpy only)
  group = parser.add_mutually_exclusive_group()
  group.add_argument("--units", choices=tuple(io.UNITS), default=None,
                     help="the unit of the files' coordinates: m, cm, mm, ft (international "
                          "foot, 0.3048 m) or us-ft (US survey foot, 1200/3937 m); the same as "
                          "--scale with that factor, and the printed and written figures say "
                          "the unit. Default: the unit a LAS/LAZ header's CRS names, else "
                          "metres (the presets' unit)")
  group.add_argument("--scale", type=float, default=None, metavar="FACTOR",
                     help=f"multiply {converted} by FACTOR first (0.001 for millimetres), for "
                          "a unit --units does not name; the printed and written figures stay "
                          "in the files' units ('file units')")


def check_unit_arguments(parser: argparse.ArgumentParser, args) -> None:
  if args.scale is not None and not (math.isfinite(args.scale) and args.scale > 0):
    parser.error(f"--scale {args.scale}: give a positive factor (0.001 turns millimetres into "
                 "metres; --units ft and --units us-ft convert feet).")


@dataclasses.dataclass(frozen=True)
class FileScale:
  """How a command's files are turned into metres.

  Attributes:
    factor: metres per file unit (what every coordinate the user gives is multiplied by).
    label: the files' unit as printed and written: "m", "ft", ..., or "file units" (--scale).
    given: how the unit was set, for the unit check's messages ("--units ft", "--scale 0.5", a
      LAS header's unit); None when nothing set it (the files are taken to be in metres).
  """

  factor: float = 1.0
  label: str = "m"
  given: Optional[str] = None


def file_scale(args, paths: Sequence[str]) -> FileScale:
  """--units, --scale, or else the unit the clouds' LAS/LAZ headers name (logged), or metres.

  A header unit is used only when every header that names one names the same: one factor
  converts every cloud of a run (and the transforms between them). Clouds of other formats carry
  no unit and are taken to be in the headers' unit.

  Raises:
    InputError: the headers name different units.
  """
  from spinnet_jax.storage import io  # pylint: disable=g-import-not-at-top  (numpy only)
  if getattr(args, "units", None):
    return FileScale(io.UNITS[args.units], args.units, f"--units {args.units}")
  if args.scale is not None:
    return FileScale(args.scale, "file units", f"--scale {args.scale:g}")
  found = {str(p): unit for p in paths
           if (unit := io.read_file_unit(p)) is not None}
  if not found:
    return FileScale()
  factors = {round(unit.metres, 12) for unit in found.values()}
  if len(factors) > 1:
    raise InputError("the LAS/LAZ headers name different units: " + ", ".join(
        f"{p} {u.name}" for p, u in found.items()) + "; convert the files to one unit (one "
        "factor converts every cloud of a run), or give --units or --scale.")
  for path, unit in found.items():
    logging.info("%s: coordinates in %s (%s), read from %s; converting to metres (x %.10g). "
                 "--units or --scale overrides it.", path, io.UNIT_NAMES.get(unit.name, unit.name),
                 unit.name, unit.source, unit.metres)
  unit = next(iter(found.values()))
  others = [str(p) for p in paths if str(p) not in found]
  if others:
    logging.info("%s carr%s no unit: taken to be in %s too.", ", ".join(others[:3]) +
                 (" ..." if len(others) > 3 else ""), "ies" if len(others) == 1 else "y",
                 unit.name)
  return FileScale(unit.metres, unit.name, f"converting from {unit.name} (the LAS header's unit)")


def read_scaled_clouds(args, names, load_model, scale_warning, sensor):
  """(units, model, {name: cloud in metres}, {name: sensor} or None) for many clouds' commands:
  each file read, converted by --units/--scale (or its LAS unit), and checked against the
  preset's spacing (a warning each)."""
  from spinnet_jax.storage import io  # pylint: disable=g-import-not-at-top
  units = file_scale(args, names)
  model = load_model(args)
  clouds = {name: io.read_point_cloud(name) * units.factor for name in names}
  for name, cloud in clouds.items():
    warning = scale_warning(cloud, model.preset, name, units.given)
    if warning:
      logging.warning("%s", warning)
  sensors = None if sensor is None else {name: units.factor * sensor[0] for name in names}
  return units, model, clouds, sensors
