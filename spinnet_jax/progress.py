"""One progress bar for every long loop of the package: tqdm on a terminal, silent elsewhere."""

from __future__ import annotations

import sys
from typing import Iterable, Optional


class _Silent:
  """What `progress_bar` returns off a terminal: the same calls, no output."""

  def update(self, _=1):
    pass

  def close(self):
    pass


def progress_bar(total: int, desc: str, unit: str = "it"):
  """A bar to `update(n)` and `close()`: tqdm where stderr is a terminal, a silent one elsewhere.

  A single step (total <= 1) gets no bar: it would only flash.
  """
  if sys.stderr.isatty() and total > 1:
    from tqdm.auto import tqdm  # pylint: disable=g-import-not-at-top
    return tqdm(total=total, desc=desc, unit=unit)
  return _Silent()


def progress(iterable: Iterable, desc: str, total: Optional[int] = None, unit: str = "it"):
  """`iterable` with a bar on a terminal (see `progress_bar`); unchanged elsewhere."""
  if not sys.stderr.isatty():
    return iterable
  from tqdm.auto import tqdm  # pylint: disable=g-import-not-at-top
  return tqdm(iterable, desc=desc, total=total, unit=unit)
