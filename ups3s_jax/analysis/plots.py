"""Figures of the linear analysis (matplotlib ``Figure`` objects, built without pyplot, so no
backend is chosen here; save them with ``ups3s_jax.plotting.save_figure``)."""

from __future__ import annotations

import numpy as np

__all__ = ["bode_figure", "frf_figure", "step_figure"]


def _figure(rows: int, height: float = 3.0, width: float = 8.0):
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(width, height * rows))
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def bode_figure(freq_hz, responses: dict, title: str = "", unit: str = ""):
    """Bode plot: ``responses`` {label: complex (F,)}; magnitude (dB) and phase (deg) against
    frequency (Hz, log). Returns the Figure."""
    fig, (ax_m, ax_p) = _figure(2)
    f = np.asarray(freq_hz)
    for label, h in responses.items():
        h = np.asarray(h)
        ax_m.semilogx(f, 20 * np.log10(np.abs(h)), label=label)
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(h))), label=label)
    ax_m.set_ylabel(f"|H| (dB{', ' + unit if unit else ''})")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz)")
    for ax in (ax_m, ax_p):
        ax.grid(alpha=0.3, which="both")
    ax_m.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def frf_figure(measured: dict, title: str = ""):
    """Measured FRFs (markers) over their linear predictions (lines), with coherence.
    ``measured`` {label: dict(f, H, coherence, linear)} (as returned by
    ``experiments.reference_frf``). Returns the Figure."""
    fig, (ax_m, ax_p, ax_c) = _figure(3, 2.6)
    for i, (label, d) in enumerate(measured.items()):
        color = f"C{i}"
        f, h, lin = np.asarray(d["f"]), np.asarray(d["H"]), np.asarray(d["linear"])
        ax_m.semilogx(f, 20 * np.log10(np.abs(lin)), color=color, lw=1)
        ax_m.semilogx(f, 20 * np.log10(np.abs(h)), "o", ms=2.5, color=color, label=label)
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(lin))), color=color, lw=1)
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(h))), "o", ms=2.5, color=color)
        ax_c.semilogx(f, np.asarray(d["coherence"]), "o-", ms=2, lw=0.5, color=color)
    ax_m.set_ylabel("|H| (dB)")
    ax_p.set_ylabel("phase (deg)")
    ax_c.set_ylabel("coherence")
    ax_c.set_ylim(0, 1.05)
    ax_c.set_xlabel("frequency (Hz)  (markers: nonlinear rollout, lines: linearisation)")
    for ax in (ax_m, ax_p, ax_c):
        ax.grid(alpha=0.3, which="both")
    ax_m.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def step_figure(records: dict, title: str = "", ylabel: str = ""):
    """Time responses: ``records`` {label: (t, y_nonlinear, y_linear)}. Returns the Figure."""
    fig, (ax,) = _figure(1, 4.0)
    for i, (label, (t, y, yl)) in enumerate(records.items()):
        ax.plot(t, y, color=f"C{i}", lw=1.2, label=f"{label}")
        ax.plot(t, yl, "--", color=f"C{i}", lw=0.9)
    ax.set_xlabel("t (s)  (solid: nonlinear rollout, dashed: linearisation)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
