"""Figures of sweeps: every function returns a matplotlib Figure (built without pyplot, so the
backend is left alone; save one with ``ups3s_jax.plotting.save_figure``).

plot_heatmap        a metric (default mean z_c) over two grid axes (bulk modulus x payload)
plot_distribution   histogram and empirical CDF of a metric, one curve per sweep
plot_failure_map    per sample / cell: ok, valve saturation, end-stop contact, diverged
plot_comparison     robustness comparison of several controllers (CDF + statistics + failures)

Diverged samples never enter a histogram, CDF or mean: they are counted in the legends / titles.
"""

from __future__ import annotations

import numpy as np

from .runner import SweepResult
from .spec import parse_target

__all__ = ["plot_heatmap", "plot_distribution", "plot_failure_map", "plot_comparison",
           "failure_category", "CATEGORIES"]

CATEGORIES = ("ok", "valve saturation", "end-stop contact", "diverged")
_CAT_COLORS = ("#4daf4a", "#ffd92f", "#ff7f00", "#e41a1c")
_LABELS = {"zc_mean": "mean $z_c$ (rad)", "zc_peak": "peak $z_c$ (rad)",
           "zc_rms": "RMS $z_c$ (rad)", "yaw_error_peak": "peak yaw error (rad)",
           "peak_leg_force": "peak leg force (N)", "peak_pressure": "peak pressure (Pa)",
           "saturation_time": "valve saturation time (s)"}
_AXIS = {"bulk_modulus": ("bulk modulus (GPa)", 1e-9), "platform_mass": ("platform mass (kg)", 1.0),
         "supply_pressure": ("supply pressure (MPa)", 1e-6)}


def _figure(**kwargs):
    from ..plotting import new_figure

    return new_figure(**kwargs)


def _axis_label(result: SweepResult, target: str):
    name = parse_target(target).name
    label, scale = _AXIS.get(name, (name, 1.0))
    for n, ax in result.spec.grid:
        if n == name and ax.relative and name == "platform_mass":
            nominal = result.config["nominal_params"]["platform_mass"]
            return f"payload scale (x {nominal:g} kg)", 1.0 / nominal
    return label, scale


def failure_category(result: SweepResult) -> np.ndarray:
    """Per sample 0 ok, 1 valve saturation (|u| >= 1 at some time), 2 end-stop contact,
    3 diverged (the worst that happened); -1 not done."""
    m = result.metrics
    cat = np.zeros(result.n, int)
    cat[m["saturation_time"] > 0] = 1
    cat[m["end_stop"].astype(bool)] = 2
    cat[m["diverged"].astype(bool)] = 3
    cat[~result.done] = -1
    return cat


def _two_axes(result, x, y):
    names = [n for n, _ in result.spec.grid]
    if x is None or y is None:
        if len(names) < 2:
            raise ValueError("a heatmap needs a sweep with two grid axes; this one has "
                             f"{names}")
        x, y = names[0], names[1]
    return parse_target(x).name, parse_target(y).name


def _reduce_to(result, arr, x, y, reducer):
    """Reduce a per-sample array to the (x, y) grid (other axes and replicates reduced)."""
    names = [n for n, _ in result.spec.grid]
    shape = result.spec.grid_shape + (result.spec.n_samples,)
    a = np.asarray(arr, float).reshape(shape)
    ix, iy = names.index(x), names.index(y)
    a = np.moveaxis(a, (iy, ix), (0, 1))
    a = a.reshape(a.shape[0], a.shape[1], -1)
    return reducer(a)


def plot_heatmap(result: SweepResult, metric: str = "zc_mean", x: str | None = None,
                 y: str | None = None, title: str | None = None, vmax: float | None = None):
    """Mean over replicates (diverged and unresolved excluded: ``SweepResult.trusted``) of
    ``metric`` on the (x, y) grid; cells with a
    diverged replicate are marked with their diverged count."""
    import warnings

    x, y = _two_axes(result, x, y)
    vals = np.where(result.trusted(), result.metrics[metric], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        grid = _reduce_to(result, vals, x, y, lambda a: np.nanmean(a, -1))
    ndiv = _reduce_to(result, result.diverged, x, y, lambda a: np.sum(a, -1))
    xv, yv = result.grid_values(x), result.grid_values(y)
    (xl, xs), (yl, ys) = _axis_label(result, x), _axis_label(result, y)
    fig = _figure(figsize=(6.4, 4.8))
    ax = fig.subplots()
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=vmax,
                   extent=_extent(xv * xs, yv * ys))
    fig.colorbar(im, ax=ax, label=_LABELS.get(metric, metric))
    _ticks(ax, xv * xs, yv * ys)
    for i in range(grid.shape[0]):
        for j in range(grid.shape[1]):
            xc, yc = _centres(xv * xs)[j], _centres(yv * ys)[i]
            if ndiv[i, j]:
                ax.text(xc, yc, f"div {int(ndiv[i, j])}", ha="center", va="center", color="red",
                        fontsize=7)
            elif np.isfinite(grid[i, j]):
                ax.text(xc, yc, f"{grid[i, j]:.2g}", ha="center", va="center", color="w",
                        fontsize=6)
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.set_title(title or f"{result.config.get('controller', '')}: {_LABELS.get(metric, metric)}")
    return fig


def _centres(v):
    return np.asarray(v, float)


def _extent(xv, yv):
    def edges(v):
        v = np.asarray(v, float)
        if v.size == 1:
            return v[0] - 0.5, v[0] + 0.5
        d = np.diff(v)
        return v[0] - d[0] / 2, v[-1] + d[-1] / 2
    return (*edges(xv), *edges(yv))


def _ticks(ax, xv, yv):
    ax.set_xticks(xv)
    ax.set_xticklabels([f"{v:.3g}" for v in xv], fontsize=7)
    ax.set_yticks(yv)
    ax.set_yticklabels([f"{v:.3g}" for v in yv], fontsize=7)


def plot_distribution(results: dict, metric: str = "zc_mean", bins: int = 30,
                      title: str | None = None):
    """Histogram and empirical CDF of ``metric`` over the trusted samples of each sweep (not
    diverged, resolved by the step: ``SweepResult.trusted``; ``results``: {label:
    SweepResult}); the legend gives n and the numbers diverged and unresolved."""
    fig = _figure(figsize=(11, 4.2), constrained_layout=True)
    ax1, ax2 = fig.subplots(1, 2)
    finite = [np.asarray(r.metrics[metric])[r.trusted()] for r in results.values()]
    allv = np.concatenate([f[np.isfinite(f)] for f in finite]) if finite else np.zeros(0)
    edges = np.histogram_bin_edges(allv, bins=bins) if allv.size else bins
    for (label, r), v in zip(results.items(), finite):
        v = v[np.isfinite(v)]
        lab = (f"{label} (n={v.size}, diverged {int(r.diverged.sum())}, unresolved "
               f"{int((r.ok() & ~r.trusted()).sum())})")
        ax1.hist(v, bins=edges, histtype="step", lw=1.5, label=lab)
        s = np.sort(v)
        ax2.step(s, np.arange(1, s.size + 1) / max(s.size, 1), where="post", label=lab)
    ax1.set_xlabel(_LABELS.get(metric, metric))
    ax1.set_ylabel("samples")
    ax2.set_xlabel(_LABELS.get(metric, metric))
    ax2.set_ylabel("fraction of samples <= x")
    ax2.set_ylim(0, 1.02)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title or f"distribution of {_LABELS.get(metric, metric)} "
                          "(diverged and unresolved excluded)")
    return fig


def plot_failure_map(result: SweepResult, x: str | None = None, y: str | None = None,
                     title: str | None = None):
    """Grid sweep: each (x, y) cell coloured by the worst outcome over its replicates (ok,
    saturation, end stop, diverged) with the fraction of replicates that had it. Monte-Carlo
    sweep: a scatter of the samples over two varied targets (default the first two)."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    cat = failure_category(result)
    cmap = ListedColormap(_CAT_COLORS)
    fig = _figure(figsize=(6.4, 4.8))
    ax = fig.subplots()
    names = [n for n, _ in result.spec.grid]
    if len(names) >= 2 and (x is None or (parse_target(x).name in names
                                          and parse_target(y).name in names)):
        x, y = _two_axes(result, x, y)
        worst = _reduce_to(result, cat, x, y, lambda a: np.max(a, -1))
        frac = _reduce_to(result, cat, x, y,
                          lambda a: np.mean(a == np.max(a, -1, keepdims=True), -1))
        xv, yv = result.grid_values(x), result.grid_values(y)
        (xl, xs), (yl, ys) = _axis_label(result, x), _axis_label(result, y)
        ax.imshow(np.where(worst < 0, np.nan, worst), origin="lower", aspect="auto", cmap=cmap,
                  vmin=-0.5, vmax=3.5, extent=_extent(xv * xs, yv * ys))
        _ticks(ax, xv * xs, yv * ys)
        if result.spec.n_samples > 1:
            for i in range(worst.shape[0]):
                for j in range(worst.shape[1]):
                    ax.text((xv * xs)[j], (yv * ys)[i], f"{frac[i, j]:.0%}", ha="center",
                            va="center", fontsize=6)
    else:
        targets = list(result.values)
        if x is None or y is None:
            if len(targets) < 2:
                raise ValueError("a failure map needs two varied targets")
            x, y = targets[0], targets[1]
        xv, yv = np.asarray(result.values[x]), np.asarray(result.values[y])
        xv = xv if xv.ndim == 1 else xv[:, 0]
        yv = yv if yv.ndim == 1 else yv[:, 0]
        (xl, xs), (yl, ys) = _axis_label(result, x), _axis_label(result, y)
        for k in range(4):
            sel = cat == k
            ax.scatter(xv[sel] * xs, yv[sel] * ys, s=10 if k == 0 else 18, c=_CAT_COLORS[k],
                       edgecolors="k" if k else "none", linewidths=0.3)
    counts = [int(np.sum(cat == k)) for k in range(4)]
    ax.legend(handles=[Patch(color=c, label=f"{n} ({k})") for c, n, k in
                       zip(_CAT_COLORS, CATEGORIES, counts)], fontsize=7, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.set_title(title or f"{result.config.get('controller', '')}: failure map")
    return fig


def plot_comparison(results: dict, metric: str = "zc_mean", title: str | None = None):
    """Robustness of several controllers on the same samples ({label: SweepResult}): CDF of
    ``metric``, its mean / median / p95 / max bars, and the failure counts."""
    import warnings

    fig = _figure(figsize=(14, 4.2), constrained_layout=True)
    axes = fig.subplots(1, 3)
    labels = list(results)
    stats = {"mean": [], "median": [], "p95": [], "max": []}
    fails = {c: [] for c in CATEGORIES[1:]}
    for label, r in results.items():
        v = np.asarray(r.metrics[metric])[r.trusted()]
        v = v[np.isfinite(v)]
        s = np.sort(v)
        axes[0].step(s, np.arange(1, s.size + 1) / max(s.size, 1), where="post",
                     label=f"{label} (diverged {int(r.diverged.sum())}, unresolved "
                           f"{int((r.ok() & ~r.trusted()).sum())})")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            stats["mean"].append(np.mean(v) if v.size else np.nan)
            stats["median"].append(np.median(v) if v.size else np.nan)
            stats["p95"].append(np.percentile(v, 95) if v.size else np.nan)
            stats["max"].append(np.max(v) if v.size else np.nan)
        cat = failure_category(r)
        for k, c in enumerate(CATEGORIES[1:], 1):
            fails[c].append(int(np.sum(cat == k)))
    axes[0].set_xlabel(_LABELS.get(metric, metric))
    axes[0].set_ylabel("fraction of samples <= x")
    axes[0].legend(fontsize=7)
    axes[0].grid(alpha=0.3)
    w = 0.8 / len(stats)
    xs = np.arange(len(labels))
    for k, (name, vals) in enumerate(stats.items()):
        axes[1].bar(xs + (k - 1.5) * w, vals, w, label=name)
    axes[1].set_xticks(xs)
    axes[1].set_xticklabels(labels, fontsize=8, rotation=25, ha="right")
    axes[1].set_ylabel(_LABELS.get(metric, metric))
    axes[1].legend(fontsize=7)
    axes[1].set_title("over trusted samples (diverged and unresolved excluded)")
    w = 0.8 / len(fails)
    for k, (name, vals) in enumerate(fails.items()):
        axes[2].bar(xs + (k - 1) * w, vals, w, label=name, color=_CAT_COLORS[k + 1])
    axes[2].set_xticks(xs)
    axes[2].set_xticklabels(labels, fontsize=8, rotation=25, ha="right")
    axes[2].set_ylabel("samples (worst outcome)")
    axes[2].legend(fontsize=7)
    fig.suptitle(title or "robustness comparison")
    return fig
