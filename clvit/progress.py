"""Progress of long loops: a redrawn bar on a terminal, plain lines in a file or a pipe.

A tqdm bar redraws itself with carriage returns. A terminal shows that as one line that moves;
a log file (CI, `make demo > log`) keeps every redraw, thousands of fragments glued by '\\r'.
So `progress_bar` gives a tqdm bar only when its stream is a terminal, and otherwise a `LineProgress`
that prints one plain line every `every` items and one when it closes:

    for batch in progress_bar(loader, desc="epoch 1/20", unit="batch"):
        ...
    # terminal:  epoch 1/20:  45%|████▌     | 18/40 [00:09<00:11,  1.9batch/s, loss=0.412]
    # log file:  epoch 1/20: 10/40 batch, 5.2 s, loss=0.412
    #            epoch 1/20: 20/40 batch, 10.4 s, loss=0.398  ...

Both have what the loops use: iteration, `update(n)`, `set_postfix(**values)`, `close()` and
`with`. `every=None` means about ten lines per loop when the total is known (else every 100
items); `every=0` prints only the closing line.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable
from typing import IO


def is_terminal(stream: IO) -> bool:
    """True when `stream` is an open terminal (a redrawn bar makes sense there)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_bar(
    iterable: Iterable | None = None,
    *,
    desc: str = "",
    total: int | None = None,
    unit: str = "it",
    enabled: bool = True,
    stream: IO | None = None,
    every: int | None = None,
    leave: bool = True,
    initial: int = 0,
):
    """A progress bar over `iterable` (or one driven by `update`) written to `stream` (default
    stderr): tqdm on a terminal, LineProgress elsewhere, nothing at all unless `enabled`."""
    stream = sys.stderr if stream is None else stream
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = initial + len(iterable)
    if enabled and is_terminal(stream):
        from tqdm import tqdm

        return tqdm(
            iterable, desc=desc, total=total, unit=unit, file=stream, leave=leave, initial=initial, dynamic_ncols=True
        )
    return LineProgress(
        iterable,
        desc=desc,
        total=total,
        unit=unit,
        stream=stream if enabled else None,
        every=every,
        leave=leave,
        initial=initial,
    )


class LineProgress:
    """Counts items and prints `desc: n/total unit, seconds, postfix` as whole lines."""

    def __init__(
        self,
        iterable: Iterable | None = None,
        *,
        desc: str = "",
        total: int | None = None,
        unit: str = "it",
        stream: IO | None = None,
        every: int | None = None,
        leave: bool = True,
        initial: int = 0,
    ):
        self.iterable, self.desc, self.total, self.unit = iterable, desc, total, unit
        self.stream, self.leave = stream, leave
        self.every = every if every is not None else (-(-total // 10) if total else 100)  # ceil(total / 10)
        self.n = initial
        self.postfix = ""
        self.started_s = time.perf_counter()
        self.closed = False

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        before = self.n
        self.n += n
        if self.every and self.n // self.every > before // self.every and self.n != self.total:
            self._print()  # the last item's line comes from close()

    def set_postfix(self, **values) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if not self.closed and self.leave:
            self._print()
        self.closed = True

    def _print(self) -> None:
        if self.stream is None:
            return
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        line = f"{self.desc}: {count} {self.unit}, {time.perf_counter() - self.started_s:.1f} s"
        self.stream.write(line + (f", {self.postfix}" if self.postfix else "") + "\n")
        self.stream.flush()
