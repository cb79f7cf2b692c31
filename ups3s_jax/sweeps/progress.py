"""A plain-text progress bar for sweeps (carriage return, no dependencies)."""

from __future__ import annotations

import math
import sys
import time

__all__ = ["ProgressBar", "format_seconds"]


def format_seconds(s: float) -> str:
    if s is None or not math.isfinite(s):
        return "--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


class ProgressBar:
    """``progress`` callback for :func:`run_sweep`: one line rewritten with ``\\r``:

        sweep [##########..........]  12/24 chunks  768/1536 samples  9.8 samples/s  ETA 2m11s  diverged 3

    Writes to ``stream`` (default stderr); ``finish()`` ends the line."""

    def __init__(self, label: str = "sweep", width: int = 24, stream=None, min_interval: float = 0.0):
        self.label, self.width = label, width
        self.stream = sys.stderr if stream is None else stream
        self.min_interval = min_interval
        self._last = 0.0
        self._shown = False
        self.t0 = time.perf_counter()

    def __call__(self, info: dict) -> None:
        now = time.perf_counter()
        final = info["chunks_done"] >= info["chunks_total"]
        if not final and now - self._last < self.min_interval:
            return
        self._last = now
        frac = info["samples_done"] / info["n_samples"] if info["n_samples"] else 1.0
        fill = int(round(frac * self.width))
        rate = info.get("samples_per_s")
        rate_s = f"{rate:.3g} samples/s" if rate is not None and math.isfinite(rate) else "-- samples/s"
        text = (f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] "
                f"{info['chunks_done']}/{info['chunks_total']} chunks  "
                f"{info['samples_done']}/{info['n_samples']} samples  {rate_s}  "
                f"ETA {format_seconds(info.get('eta_s'))}  diverged {info.get('n_diverged', 0)}")
        self.stream.write(text)
        self.stream.flush()
        self._shown = True

    def finish(self) -> None:
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
