"""One progress bar for every long run (tune, sweep, simulate, paper): a line on stderr
rewritten with ``\\r``, with the rate and an ETA, e.g.

    sweep pid [##########..........]  12/24 chunks  9.8 samples/s  ETA 2m11s  diverged 3

The standard library is enough for one line like this, so there is no tqdm dependency. The bar
writes nothing when ``enabled`` is False; ``finish()`` ends the line.
"""

from __future__ import annotations

import math
import sys
import time

__all__ = ["ProgressBar", "format_seconds"]


def format_seconds(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


class ProgressBar:
    """``update(done, total, unit, rate=None, eta=None, extra="")`` redraws the line; the ETA
    defaults to the time per unit since the first update with some units done (so the
    compilation before the first unit does not inflate it) times the units left; from the
    start until then."""

    def __init__(self, label: str = "", width: int = 24, stream=None, enabled: bool = True,
                 min_interval: float = 0.0):
        self.label, self.width, self.enabled = label, width, enabled
        self.stream = sys.stderr if stream is None else stream
        self.min_interval = min_interval
        self.t0 = time.perf_counter()
        self._last = -math.inf
        self._shown = False
        self._first = None          # (time, done) of the first update with done > 0

    def update(self, done, total, unit: str = "", rate: str | None = None,
               eta: float | None = None, extra: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._first is None and done > 0:
            self._first = (now, done)
        if done < total and now - self._last < self.min_interval:
            return
        self._last = now
        elapsed = now - self.t0
        frac = done / total if total else 1.0
        fill = int(round(min(max(frac, 0.0), 1.0) * self.width))
        if eta is None and 0 < done < total:
            t1, d1 = self._first
            eta = ((now - t1) / (done - d1) if done > d1 else elapsed / done) * (total - done)
        elif done >= total:
            eta = 0.0
        parts = [f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}]",
                 f"{done}/{total}" + (f" {unit}" if unit else "")]
        if rate:
            parts.append(rate)
        parts.append(f"ETA {format_seconds(eta)}" if done < total
                     else f"{format_seconds(elapsed)} elapsed")
        if extra:
            parts.append(extra)
        self.stream.write("  ".join(parts))
        self.stream.flush()
        self._shown = True

    def finish(self) -> None:
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
