"""What every entry point shares: quiet start-up, plain log lines, one-line user errors.

`spinnet-register`, `spinnet-describe`, `train.py` and `evaluate.py` call these at start-up; they
change process-wide logging, which is why only entry points use them. Nothing here acts at
import.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback

from spinnet_jax.errors import InputError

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
