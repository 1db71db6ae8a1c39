"""One progress report for every long loop of the package: tqdm on a terminal, log lines elsewhere.

Where stderr is a terminal, a tqdm bar. Elsewhere (a log file, a notebook, a batch job) a bar's
redraws would be noise, so the loop logs a plain line through the `spinnet_jax.progress` logger
at most every `LOG_INTERVAL_S` seconds: done/total, the rate and the time left, and a last line
when a loop that logged finishes. The package adds no handler: an entry point's (or the user's)
logging set-up decides where the lines go; a program that configures no logging sees none.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Iterable, Optional

logger = logging.getLogger(__name__)

# Seconds between two log lines of one loop off a terminal (the first comes after as long).
LOG_INTERVAL_S = 45.0
_clock = time.monotonic  # a module attribute, so that tests can move time


def _duration(seconds: float) -> str:
  if seconds < 120:
    return f"{seconds:.0f} s"
  if seconds < 5400:
    return f"{seconds / 60:.0f} min"
  return f"{seconds / 3600:.1f} h"


class _LogLines:
  """What `progress_bar` returns off a terminal: the same calls, a log line now and then."""

  def __init__(self, total: Optional[int], desc: str, unit: str):
    self.total, self.desc, self.unit = total, desc, unit
    self.done = 0
    self.start = self.last = _clock()
    self.logged = False

  def update(self, n=1):
    self.done += n
    now = _clock()
    if now - self.last >= LOG_INTERVAL_S:
      self.last, self.logged = now, True
      logger.info("%s", self._line(now))

  def close(self):
    if self.logged:  # a loop too short to log a line does not log its end either
      elapsed = _clock() - self.start
      logger.info("%s: %d %s done in %s (%.3g %s/s)", self.desc, self.done, self.unit,
                  _duration(elapsed), self.done / max(elapsed, 1e-9), self.unit)
      self.logged = False

  def _line(self, now: float) -> str:
    elapsed = max(now - self.start, 1e-9)
    rate = self.done / elapsed
    if not self.total:
      return f"{self.desc}: {self.done} {self.unit} ({rate:.3g} {self.unit}/s)"
    left = (self.total - self.done) / rate if rate > 0 else float("inf")
    eta = _duration(left) if left != float("inf") else "unknown"
    return (f"{self.desc}: {self.done}/{self.total} {self.unit} "
            f"({100 * self.done / self.total:.0f}%), {rate:.3g} {self.unit}/s, about {eta} left")


class _Silent:
  """A single step: nothing to report."""

  def update(self, _=1):
    pass

  def close(self):
    pass


def progress_bar(total: int, desc: str, unit: str = "it"):
  """A bar to `update(n)` and `close()`: tqdm where stderr is a terminal, log lines elsewhere.

  A single step (total <= 1) gets neither: a bar would only flash.
  """
  if total <= 1:
    return _Silent()
  if sys.stderr.isatty():
    from tqdm.auto import tqdm  # pylint: disable=g-import-not-at-top
    return tqdm(total=total, desc=desc, unit=unit)
  return _LogLines(total, desc, unit)


def progress(iterable: Iterable, desc: str, total: Optional[int] = None, unit: str = "it"):
  """`iterable` with a bar on a terminal, with log lines elsewhere (see `progress_bar`)."""
  if sys.stderr.isatty():
    from tqdm.auto import tqdm  # pylint: disable=g-import-not-at-top
    return tqdm(iterable, desc=desc, total=total, unit=unit)
  if total is None:
    total = len(iterable) if hasattr(iterable, "__len__") else None
  return _logged(iterable, _LogLines(total, desc, unit))


def _logged(iterable: Iterable, lines: _LogLines):
  try:
    for item in iterable:
      yield item
      lines.update(1)
  finally:
    lines.close()
