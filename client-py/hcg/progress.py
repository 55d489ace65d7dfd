"""Progress of long loops, the one helper every command's bars go through: a tqdm bar on a
terminal; in a log (stderr not a terminal: a file, a pipe, a cluster job) no redraws, only a
line every ``HCG_PROGRESS_INTERVAL_S`` seconds (30 by default) and one when the loop ends;
nothing when a caller (a test, ``--quiet``) asks for quiet."""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO

from tqdm import tqdm

DEFAULT_INTERVAL_S = 30.0


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def write(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


class LogLines:
    """A bar for a log: ``desc: n/total unit`` (with the postfix) at most once per
    ``interval_s`` while it runs, and once, with the seconds it took, when closed."""

    def __init__(
        self,
        stream: TextIO,
        total: int | None = None,
        initial: int = 0,
        desc: str = "",
        unit: str = "it",
        interval_s: float = DEFAULT_INTERVAL_S,
    ):
        self.stream, self.total, self.n, self.initial = stream, total, initial, initial
        self.desc, self.unit, self.interval_s = desc, unit, interval_s
        self.postfix = ""
        self.started = self.last = time.monotonic()
        self.closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.interval_s:
            self.last = now
            self._line(now)

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, **kwargs) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def write(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._line(time.monotonic(), final=True)

    def _line(self, now: float, final: bool = False) -> None:
        of = f"/{self.total}" if self.total is not None else ""
        head = f"{self.desc}: " if self.desc else ""
        if final and self.n == self.initial:
            self.write(f"{head}{self.n}{of} {self.unit}s already done, nothing left to do")
            return
        took = now - self.started
        rate = (self.n - self.initial) / took if took > 0 else 0.0
        text = f"{head}{self.n}{of} {self.unit}s, {took:.1f} s ({rate:.3g} {self.unit}/s)"
        if self.initial:
            text += f", resumed at {self.initial}"
        if self.postfix:
            text += f"; {self.postfix}"
        self.write(text + (" (done)" if final else ""))


def is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def interval_s() -> float:
    """Seconds between a log's progress lines: ``HCG_PROGRESS_INTERVAL_S``, else 30."""
    text = os.environ.get("HCG_PROGRESS_INTERVAL_S")
    if not text:
        return DEFAULT_INTERVAL_S
    try:
        return max(0.0, float(text))
    except ValueError:
        raise ValueError(f"HCG_PROGRESS_INTERVAL_S={text!r} is not a number of seconds") from None


def progress_bar(enabled: bool, **kwargs):
    """A tqdm bar (``total``, ``initial``, ``desc``, ``unit``) on a terminal, ``LogLines``
    when stderr is not one, nothing when not ``enabled``."""
    if not enabled:
        return _Silent()
    stream = sys.stderr
    if is_terminal(stream):
        return tqdm(dynamic_ncols=True, file=stream, **kwargs)
    return LogLines(stream, interval_s=interval_s(), **kwargs)
