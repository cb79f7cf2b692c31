"""Sweep options as text (what ``ups3s sweep`` parses) -> a :class:`SweepSpec`, and the
printed summary of a result. The command line itself is in ``ups3s.cli``.

    ups3s sweep --grid bulk_modulus=2e8:1.4e9:7 --grid platform_mass=rel:0.5:2:7 \\
                --controller pid --duration 20 --out out/sweep_grid
    ups3s sweep --standard-mc --n-samples 1024 --controller compound --out out/sweep_mc
    ups3s sweep --dist bulk_modulus='uniform(2e8,1.4e9)' --dist platform_mass='rel:uniform(0.5,2)' \\
                --dist platform_com='normal([0,0,0.1],[0.03,0.03,0.03])' --n-samples 256
    ups3s sweep --spec spec.json ...       (SweepSpec.to_dict() format)

Grid values: LO:HI:N (linspace), log:LO:HI:N (logspace) or V1,V2,... ; distributions:
KIND(ARG, ...) with the arguments in the order of the kind (uniform(low, high), normal(mean,
std), truncated_normal(mean, std, low, high), log_uniform(low, high), log_normal(median, sigma),
choice([v, ...]), fixed(value)); prefix rel: for factors on the nominal value.
"""

from __future__ import annotations

import json
import pathlib
import re

import numpy as np

__all__ = ["parse_grid_arg", "parse_dist_arg", "spec_from_options", "read_spec_file",
           "print_summary"]


_NUM = r"[-+0-9.eE]+"


def parse_grid_arg(text: str):
    """'NAME=[rel:]LO:HI:N' | 'NAME=[rel:]log:LO:HI:N' | 'NAME=[rel:]V1,V2,...' ->
    (name, GridAxis)."""
    from . import spec as S

    name, sep, rhs = text.partition("=")
    if not sep:
        raise ValueError(f"--grid {text!r}: expected NAME=VALUES")
    rhs = rhs.strip()
    relative = rhs.startswith("rel:")
    rhs = rhs[4:] if relative else rhs
    try:
        if rhs.startswith("log:"):
            lo, hi, n = rhs[4:].split(":")
            return name.strip(), S.logspace(float(lo), float(hi), int(n), relative)
        if ":" in rhs:
            lo, hi, n = rhs.split(":")
            return name.strip(), S.linspace(float(lo), float(hi), int(n), relative)
        return name.strip(), S.values([float(v) for v in rhs.split(",")], relative)
    except ValueError as err:
        raise ValueError(f"--grid {text!r}: {err}") from None


def parse_dist_arg(text: str):
    """'NAME=[rel:]KIND(ARG, ...)' -> (name, Distribution) (arguments as JSON values)."""
    from . import spec as S

    name, sep, rhs = text.partition("=")
    if not sep:
        raise ValueError(f"--dist {text!r}: expected NAME=KIND(ARGS)")
    rhs = rhs.strip()
    relative = rhs.startswith("rel:")
    rhs = rhs[4:] if relative else rhs
    m = re.fullmatch(r"\s*([A-Za-z_]+)\s*\((.*)\)\s*", rhs)
    if not m:
        raise ValueError(f"--dist {text!r}: expected KIND(ARG, ...), e.g. uniform(2e8,1.4e9)")
    kind = S._ALIASES.get(m.group(1), m.group(1))
    if kind not in S._KINDS:
        raise ValueError(f"--dist {text!r}: kind {kind!r} is not allowed: must be one of "
                         f"{sorted(S._KINDS)}")
    try:
        args = json.loads("[" + m.group(2) + "]")
    except json.JSONDecodeError:
        raise ValueError(f"--dist {text!r}: the arguments must be numbers or [lists]") from None
    need = S._KINDS[kind]
    if len(args) != len(need):
        raise ValueError(f"--dist {text!r}: {kind} takes {len(need)} argument(s) "
                         f"({', '.join(need)}), got {len(args)}")
    return name.strip(), S._make(kind, relative, name.strip(), **dict(zip(need, args)))


def read_spec_file(path) -> dict:
    """The JSON object of a sweep spec file ({grid, distributions, n_samples, seed});
    ``ValueError`` naming the file for a missing, unreadable or malformed one."""
    from ..io import read_json_object

    p = pathlib.Path(path)
    base = read_json_object(p, "spec file")
    unknown = sorted(set(base) - {"grid", "distributions", "n_samples", "seed"})
    if unknown:
        raise ValueError(f"spec file {p}: unknown key(s) {unknown}")
    return base


def spec_from_options(spec_file=None, grid=(), dist=(), standard_grid: bool = False,
                      standard_mc: bool = False, n_samples: int | None = None,
                      seed: int | None = None):
    """A :class:`SweepSpec` from the options of ``ups3s sweep``: a spec file, then the standard
    grid / distributions, then ``--grid`` / ``--dist`` texts (see :func:`parse_grid_arg`,
    :func:`parse_dist_arg`), n_samples and seed. ``ValueError`` for anything invalid."""
    from .spec import SweepSpec
    from .standard import standard_distributions, standard_grid as std_grid

    base = read_spec_file(spec_file) if spec_file else {}
    grid_axes = dict(base.get("grid", {}))
    dists = dict(base.get("distributions", {}))
    if standard_grid:
        grid_axes.update(std_grid())
    if standard_mc:
        dists.update(standard_distributions())
    for g in grid:
        k, v = parse_grid_arg(g)
        grid_axes[k] = v
    for d in dist:
        k, v = parse_dist_arg(d)
        dists[k] = v
    n = n_samples if n_samples is not None else base.get("n_samples", 1)
    seed = seed if seed is not None else base.get("seed", 0)
    if not grid_axes and not dists and n == 1:
        raise ValueError("nothing to sweep: give --grid, --dist, --spec, --standard-grid, "
                         "--standard-mc or --n-samples > 1 (sensor-noise replicates)")
    return SweepSpec(grid_axes, dists, n, seed)


def _fmt(stats, key="mean"):
    v = stats.get(key)
    return "--" if v is None else f"{v:.3e}"


def print_summary(result, stream=None) -> None:
    s = result.summary()
    t = result.timing
    w = result.config["metric_window_start_s"]
    p = lambda *a: print(*a, file=stream)  # noqa: E731
    p(f"sweep {result.config['controller']} ({result.config['gains_source']} gains): "
      f"{s['n_done']}/{s['n_samples']} samples done" + ("" if s["complete"] else "  [PARTIAL]"))
    p(f"  failures: {s['n_failed']} ({s['n_diverged']} diverged, {s['n_end_stop']} end-stop "
      f"contact); {s['n_saturated']} with valve saturation")
    if s.get("n_refined"):
        shown = s["refined_samples"][:10]
        p(f"  {s['n_refined']} sample(s) rerun with {s['refine_substeps']} substeps (diverged or "
          f"flagged unresolved by the step's error estimate; their results are the rerun's): "
          f"{shown}" + (" ..." if s["n_refined"] > 10 else ""))
    if s.get("n_unresolved"):
        shown = s["unresolved_samples"][:10]
        p(f"  {s['n_unresolved']} sample(s) NOT RESOLVED by the step (local error estimate over "
          f"its tolerance; excluded from the statistics; rerun them with more --substeps, "
          f"docs/model.md section 6): {shown}" + (" ..." if s["n_unresolved"] > 10 else ""))
    if s.get("conditioning_checked") and not s["n_ill_conditioned"]:
        spread = np.asarray(result.metrics["zc_mean_spread"], float)
        tol = result.config.get("conditioning", {}).get("tolerance")
        p(f"  conditioning check: every sample well conditioned (twins with the start's yaw "
          f"offset by a few 1e-5 rad move mean z_c by at most {np.nanmax(spread):.1e}"
          + (f" <= {tol:g})" if tol is not None else ")"))
    elif s.get("conditioning_checked"):
        shown = s["ill_conditioned_samples"][:10]
        p(f"  conditioning check: {s['n_ill_conditioned']} sample(s) ILL-CONDITIONED (a twin "
          f"with the start's yaw offset by a few 1e-5 rad moves mean z_c by more than the "
          f"check's tolerance: their value is one draw of a sensitive loop, kept in the "
          f"statistics; docs/model.md section 6)" + (f": {shown}" if shown else "")
          + (" ..." if s["n_ill_conditioned"] > 10 else ""))
    else:
        p("  conditioning: not checked (--conditioning, run_sweep(conditioning=...): two twins "
          "per sample flag the samples whose mean z_c no step determines; ~2.7x the cost)")
    if isinstance(result.timing.get("refinement"), str):
        p(f"  refinement {result.timing['refinement']}")
    if s["diverged_samples"]:
        shown = s["diverged_samples"][:10]
        p(f"  diverged samples (excluded from the statistics): {shown}"
          + (" ..." if len(s["diverged_samples"]) > 10 else ""))
    ms = s["metrics"]
    p(f"  over {ms['zc_mean'].get('n', 0)} trusted samples (not diverged, resolved), "
      f"window t >= {w:g} s:")
    for key, label in (("zc_mean", "mean z_c"), ("zc_peak", "peak z_c"), ("zc_rms", "RMS z_c"),
                       ("yaw_error_peak", "peak yaw error"), ("peak_leg_force", "peak leg force"),
                       ("peak_pressure", "peak pressure"), ("saturation_time", "saturation time")):
        st = ms[key]
        p(f"    {label:<17s} mean {_fmt(st)}  median {_fmt(st, 'median')}  "
          f"p95 {_fmt(st, 'p95')}  max {_fmt(st, 'max')}")
    if s.get("worst_zc_mean"):
        w0 = s["worst_zc_mean"][0]
        vals = ", ".join(f"{k}={v}" for k, v in w0.items() if k not in ("sample", "zc_mean"))
        p(f"  worst mean z_c {w0['zc_mean']:.3e} rad at sample {w0['sample']} ({vals})")
    rate = t.get("samples_per_s")
    p(f"  wall time {t.get('wall_s', float('nan')):.1f} s; computed {t.get('samples_computed', 0)}"
      f" samples ({t.get('chunks_loaded', 0)} chunks loaded from disk)"
      + (f", {rate:.3g} samples/s" if rate else "")
      + f" on {t.get('n_local_devices', 1)} device(s) x {t.get('process_count', 1)} process(es)")
