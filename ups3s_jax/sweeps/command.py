"""``ups3s sweep``: argument parsing and the run (the subcommand in ``ups3s_jax.cli`` delegates
here).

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

__all__ = ["add_arguments", "run_command", "parse_grid_arg", "parse_dist_arg"]


def add_arguments(sw) -> None:
    sw.add_argument("--spec", help="sweep spec JSON ({grid, distributions, n_samples, seed})")
    sw.add_argument("--grid", action="append", default=[], metavar="NAME=VALUES",
                    help="grid axis: LO:HI:N, log:LO:HI:N or V1,V2,..; prefix rel: for factors "
                         "on the nominal value (repeatable; Cartesian product)")
    sw.add_argument("--dist", action="append", default=[], metavar="NAME=KIND(ARGS)",
                    help="Monte-Carlo distribution, e.g. bulk_modulus='uniform(2e8,1.4e9)', "
                         "platform_mass='rel:uniform(0.5,2)' (repeatable)")
    sw.add_argument("--standard-grid", action="store_true",
                    help="bulk modulus 2e8..1.4e9 Pa x payload 0.5x..2x, 7 x 7")
    sw.add_argument("--standard-mc", action="store_true",
                    help="the standard Monte-Carlo distributions (docs/sweeps.md)")
    sw.add_argument("--n-samples", type=int, default=None,
                    help="Monte-Carlo replicates per grid point (default 1, or the spec's)")
    sw.add_argument("--seed", type=int, default=None, help="PRNG seed (default 0)")
    sw.add_argument("--controller", default="pid", help="pid, joint or compound")
    sw.add_argument("--gains", help="gains JSON (as written by 'ups3s tune')")
    sw.add_argument("--duration", type=float, default=20.0, help="s of the paper motion (20)")
    sw.add_argument("--t-start", type=float, default=1.0,
                    help="s, start of the metric window (default 1)")
    sw.add_argument("--ideal-sensors", action="store_true", help="no noise, no quantisation")
    sw.add_argument("--model", default="full", help="plant model: full or reduced")
    sw.add_argument("--ideal-valve", action="store_true", help="spool follows u instantly")
    sw.add_argument("--substeps", type=int, default=None, help="RK4 steps per control period")
    sw.add_argument("--refine-substeps", dest="refine_substeps", type=int, default=8,
                    help="rerun diverged samples and samples with a chamber below -10 kPa with "
                         "this many substeps once the sweep is done (default 8; 0: off)")
    sw.add_argument("--chunk-size", type=int, default=64, help="samples per compiled call")
    sw.add_argument("--max-chunks", type=int, default=None,
                    help="stop after this many new chunks (a rerun resumes)")
    sw.add_argument("--restart", action="store_true",
                    help="discard finished chunks in --out and start over")
    sw.add_argument("--out", default="out/sweep", help="output folder")
    sw.add_argument("--plots", action="store_true", help="write the sweep's figures")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.add_argument("--distributed", action="store_true",
                    help="jax.distributed.initialize() first (auto-detects SLURM); with "
                         "--coordinator/--num-processes/--process-id for a manual setup")
    sw.add_argument("--coordinator", help="HOST:PORT of process 0 (with --distributed)")
    sw.add_argument("--num-processes", type=int, default=None)
    sw.add_argument("--process-id", type=int, default=None)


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


def build_spec(args):
    from .spec import SweepSpec
    from .standard import standard_distributions, standard_grid

    base = {}
    if args.spec:
        base = json.loads(pathlib.Path(args.spec).read_text())
        unknown = sorted(set(base) - {"grid", "distributions", "n_samples", "seed"})
        if unknown:
            raise ValueError(f"{args.spec}: unknown key(s) {unknown}")
    grid = dict(base.get("grid", {}))
    dists = dict(base.get("distributions", {}))
    if args.standard_grid:
        grid.update(standard_grid())
    if args.standard_mc:
        dists.update(standard_distributions())
    for g in args.grid:
        k, v = parse_grid_arg(g)
        grid[k] = v
    for d in args.dist:
        k, v = parse_dist_arg(d)
        dists[k] = v
    n = args.n_samples if args.n_samples is not None else base.get("n_samples", 1)
    seed = args.seed if args.seed is not None else base.get("seed", 0)
    if not grid and not dists and n == 1:
        raise ValueError("nothing to sweep: give --grid, --dist, --spec, --standard-grid, "
                         "--standard-mc or --n-samples > 1 (sensor-noise replicates)")
    return SweepSpec(grid, dists, n, seed)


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
          f"a chamber below -10 kPa at the sweep's step; their results are the rerun's): {shown}"
          + (" ..." if s["n_refined"] > 10 else ""))
    if s.get("n_cavitation_unresolved"):
        shown = s["cavitation_unresolved_samples"][:10]
        p(f"  {s['n_cavitation_unresolved']} sample(s) took a chamber below -10 kPa absolute "
          f"(cavitation the RK4 step may not resolve; rerun them with more --substeps, "
          f"docs/model.md section 6): {shown}"
          + (" ..." if s["n_cavitation_unresolved"] > 10 else ""))
    if isinstance(result.timing.get("refinement"), str):
        p(f"  refinement {result.timing['refinement']}")
    if s["diverged_samples"]:
        shown = s["diverged_samples"][:10]
        p(f"  diverged samples (excluded from the statistics): {shown}"
          + (" ..." if len(s["diverged_samples"]) > 10 else ""))
    ms = s["metrics"]
    p(f"  over {ms['zc_mean'].get('n', 0)} non-diverged samples, window t >= {w:g} s:")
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


def run_command(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.distributed:
        from .runner import initialize_distributed

        initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller

    from .plots import plot_distribution, plot_failure_map, plot_heatmap
    from .progress import ProgressBar
    from .runner import run_sweep
    from .spec import describe

    rank = jax.process_index()
    try:
        spec = build_spec(args)
        controller = get_controller(args.controller)
        gains = None
        if args.gains:
            from ups3s_jax.control import load_gains

            gains = load_gains(args.gains, controller)
        config = ups.RolloutConfig(plant=ups.PlantConfig(model=args.model,
                                                         ideal_valve=args.ideal_valve))
        if args.substeps is not None:
            if args.substeps < 1:
                raise ValueError(f"--substeps = {args.substeps} is not allowed: must be >= 1")
            config = config._replace(substeps=args.substeps)
        if args.refine_substeps < 0:
            raise ValueError(f"--refine-substeps = {args.refine_substeps} is not allowed: must "
                             f"be >= 0 (0: no refinement)")
        sensors = ups.SensorConfig.ideal() if args.ideal_sensors else ups.SensorConfig()
        if rank == 0:
            print(f"ups3s sweep: {controller.name}, paper motion {args.duration:g} s, "
                  f"metric window from {args.t_start:g} s, chunks of {args.chunk_size}, "
                  f"{len(jax.local_devices())} local device(s) x {jax.process_count()} "
                  f"process(es); out {args.out}")
            print(describe(spec))
        bar = ProgressBar(f"sweep {controller.name}") if (rank == 0 and not args.no_progress) \
            else None
        result = run_sweep(spec, controller, gains, duration=args.duration, t_start=args.t_start,
                           sensors=sensors, config=config, chunk_size=args.chunk_size,
                           out_dir=args.out, resume=not args.restart, max_chunks=args.max_chunks,
                           progress=bar, refine_substeps=args.refine_substeps)
        if bar is not None:
            bar.finish()
    except ValueError as err:
        raise SystemExit(f"ups3s sweep: {err}") from None
    if rank != 0:
        return 0 if result.complete else 2
    print_summary(result)
    out = pathlib.Path(args.out)
    if result.complete:
        print(f"wrote {out / 'results.npz'} and {out / 'summary.json'} "
              f"(chunks in {out / 'chunks'})")
    else:
        print(f"partial: {int(result.done.sum())}/{result.n} samples in {out / 'chunks'}; run the "
              "same command again to resume")
    if args.plots and result.complete:
        files = [plot_distribution({controller.name: result}, out / "zc_distribution.png")]
        if len(spec.grid) >= 2:
            files.append(plot_heatmap(result, out / "zc_heatmap.png"))
        if len(spec.grid) >= 2 or len(spec.targets) >= 2:
            files.append(plot_failure_map(result, out / "failure_map.png"))
        for f in files:
            print(f"wrote {f}")
    return 0 if result.complete else 2
