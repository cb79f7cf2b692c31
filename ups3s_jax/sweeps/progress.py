"""The sweep's ``progress`` callback: :class:`ups3s_jax.progress.ProgressBar` fed with the info
dict of :func:`ups3s_jax.sweeps.run_sweep`."""

from __future__ import annotations

import math

from ..progress import ProgressBar as _Bar
from ..progress import format_seconds

__all__ = ["ProgressBar", "format_seconds"]


class ProgressBar(_Bar):
    """``progress`` callback for :func:`run_sweep`:

        sweep [##########..........]  12/24 chunks  768/1536 samples  9.8 samples/s  ETA 2m11s  diverged 3
    """

    def __init__(self, label: str = "sweep", width: int = 24, stream=None,
                 min_interval: float = 0.0):
        super().__init__(label, width, stream, min_interval=min_interval)

    def __call__(self, info: dict) -> None:
        rate = info.get("samples_per_s")
        rate_s = f"{rate:.3g} samples/s" if rate is not None and math.isfinite(rate) \
            else "-- samples/s"
        self.update(info["chunks_done"], info["chunks_total"], "chunks",
                    rate=f"{info['samples_done']}/{info['n_samples']} samples  {rate_s}",
                    eta=info.get("eta_s"), extra=f"diverged {info.get('n_diverged', 0)}")
