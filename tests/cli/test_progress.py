"""Progress off a terminal (issue 34, 8): a log file or a notebook got nothing for minutes; now a
plain line every LOG_INTERVAL_S seconds with done/total, the rate and the time left."""

from __future__ import annotations

import logging

from spinnet_jax import progress


class _Clock:
  def __init__(self):
    self.now = 1000.0

  def __call__(self):
    return self.now


def test_off_a_terminal_a_long_loop_logs_plain_lines(monkeypatch, caplog):
  clock = _Clock()
  monkeypatch.setattr(progress, "_clock", clock, raising=False)
  monkeypatch.setattr(progress.sys.stderr, "isatty", lambda: False, raising=False)
  root_handlers = list(logging.getLogger().handlers)
  with caplog.at_level(logging.INFO, logger="spinnet_jax.progress"):
    bar = progress.progress_bar(5000, "SpinNet (3dmatch)", "patch")
    for _ in range(100):  # 100 batches of 8 patches, 1 s each
      clock.now += 1.0
      bar.update(8)
    bar.close()
  lines = [r.getMessage() for r in caplog.records if r.name == "spinnet_jax.progress"]
  assert lines, "100 s of work off a terminal logged nothing"
  every = progress.LOG_INTERVAL_S
  assert 30 <= every <= 60
  assert len(lines) == int(100 // every) + 1, lines  # one per interval, and the end
  assert lines[0] == (f"SpinNet (3dmatch): {8 * int(every)}/5000 patch "
                      f"({100 * 8 * int(every) / 5000:.0f}%), 8 patch/s, about "
                      f"{(5000 - 8 * int(every)) / 8 / 60:.0f} min left"), lines[0]
  assert lines[-1].startswith("SpinNet (3dmatch): 800 patch done in 100 s"), lines[-1]
  # The library only logs: no handler of its own, none on the root logger.
  assert logging.getLogger("spinnet_jax.progress").handlers == []
  assert logging.getLogger().handlers == root_handlers


def test_a_short_loop_and_an_iterable_off_a_terminal(monkeypatch, caplog):
  clock = _Clock()
  monkeypatch.setattr(progress, "_clock", clock, raising=False)
  monkeypatch.setattr(progress.sys.stderr, "isatty", lambda: False, raising=False)
  with caplog.at_level(logging.INFO, logger="spinnet_jax.progress"):
    bar = progress.progress_bar(10, "quick", "patch")
    bar.update(10)
    bar.close()
    assert not caplog.records  # a loop shorter than the interval logs nothing
    items = []
    for item in progress.progress(range(4), desc="matching"):
      clock.now += 60.0  # an item a minute: a line each
      items.append(item)
  assert items == [0, 1, 2, 3]
  lines = [r.getMessage() for r in caplog.records]
  assert lines[0].startswith("matching: 1/4 it (25%)") and "left" in lines[0], lines
  assert lines[-1].startswith("matching: 4 it done"), lines
