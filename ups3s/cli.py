"""Command line: ``ups3s info | simulate | paper | sweep | tune | analyze``.

The top layer: it calls the library (``ups3s_jax``), the tuner (``tuning``) and the studies
(``experiments``), and turns their errors into messages. Every subcommand runs in float64
(validation precision) unless it says otherwise.

Conventions
  - a wrong option shows the subcommand's usage and the nearest option; names with a fixed set
    of values (controller, sensors, model, ...) are ``choices``;
  - a bad input or a read/write problem is one line naming what is wrong (a file: its path),
    exit status 1; ``--debug`` shows the traceback instead;
  - the output folder is checked writable before any long computation; every file is written
    atomically (``ups3s_jax.io``), so a failed write never destroys an earlier result;
  - Ctrl-C prints what was kept and how to go on, exit status 130, no temporary files left.
"""

from __future__ import annotations

import argparse
import difflib
import sys

import numpy as np

EXIT_ERROR = 1
EXIT_PARTIAL = 2          # a sweep stopped by --max-chunks: rerun to resume
EXIT_INTERRUPTED = 130


class CommandError(Exception):
    """A message for the user (one line), raised by a subcommand."""


# ---------------------------------------------------------------------------------------------
# helpers


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _writable(folder):
    """Check the output folder before the long computation (OSError naming it otherwise)."""
    from ups3s_jax.io import check_writable

    return check_writable(folder)


def _parse_overrides(pairs, p, sensors=None):
    """--set NAME=VALUE (repeatable; NAME[i]=VALUE, NAME=V1,V2,V3, sensors.NAME=VALUE) ->
    (Params, SensorConfig), validated (ups3s_jax.catalog.apply_assignments)."""
    from ups3s_jax.catalog import apply_assignments

    return apply_assignments(pairs, p, sensors, plausibility="ignore")  # simulate warns


def _controller_and_config(args):
    """(controller, gains or None, RolloutConfig) from --controller, --gains, --model,
    --ideal-valve and --substeps."""
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller, load_gains

    controller = get_controller(args.controller)
    gains = load_gains(args.gains, controller) if args.gains else None
    config = ups.RolloutConfig(plant=ups.PlantConfig(model=args.model,
                                                     ideal_valve=args.ideal_valve))
    if args.substeps is not None:
        if args.substeps < 1:
            raise ValueError(f"--substeps = {args.substeps} is not allowed: must be an "
                             "integer >= 1")
        config = config._replace(substeps=args.substeps)
    return controller, gains, config


def _compiling_notice(what: str = "the rollout") -> None:
    print(f"compiling {what} (first run ~30 s; later runs load it from the cache)",
          file=sys.stderr, flush=True)


def print_summary(label, traj):
    from ups3s_jax.metrics import error_report

    rep = error_report(traj, t_start=1.0)
    force = float(np.max(np.abs(np.asarray(traj.actuator_force))))
    if bool(traj.diverged):
        print(f"{label}: DIVERGED at t = {float(traj.first_bad_time):.4f} s")
        return
    windows = [("whole run", rep.whole_run), ("from 1 s", rep.after_transient)]
    if float(traj.t[-1]) < 1.0:         # no sample in the window: say so, not "nan"
        windows = windows[:1]
        print(f"{label} [from 1 s]: no samples (the run ends at {float(traj.t[-1]):.3g} s)")
    for name, s in windows:
        print(f"{label} [{name}]: z_c mean {float(s.zc_mean):.3e} rad, peak {float(s.zc_peak):.3e} rad, "
              f"RMS {float(s.zc_rms):.3e} rad; yaw error peak {float(s.err_peak[2]):.3e} rad")
    print(f"{label}: peak leg force {force:.0f} N")
    from ups3s_jax.rollout import accuracy_line
    print(f"{label}: {accuracy_line(traj)}")


# ---------------------------------------------------------------------------------------------
# subcommands


def cmd_info(args) -> int:
    _enable_x64()
    import jax
    import jax.numpy as jnp

    import ups3s_jax as ups
    from ups3s_jax.catalog import parameter_table
    from ups3s_jax.runtime import compilation_cache_status

    p = ups.validate_params(ups.default_params())
    print("ups3s", ups.__version__, "- parameters (SI units; see docs/model.md)")
    print(parameter_table(p, ups.SensorConfig()))
    a1, a2 = ups.piston_areas(p)
    q_home = ups.home_attitude(p)
    forces = ups.inverse_dynamics(q_home, jnp.zeros(3), jnp.zeros(3), p)
    eig = np.linalg.eigvalsh(np.asarray(ups.mass_matrix(q_home, p)))
    print("derived")
    print(f"  piston areas A1, A2          {float(a1):.5e}, {float(a2):.5e} m^2")
    print(f"  home attitude                {np.asarray(q_home)} rad")
    print(f"  home leg lengths             {np.array2string(np.asarray(ups.home_leg_lengths(p)), precision=6)} m "
          f"(L_min = {np.array2string(np.asarray(ups.min_leg_length(p)), precision=6)} m, "
          "mid-stroke)")
    print(f"  static leg forces at home    {np.array2string(np.asarray(forces), precision=4)} N "
          "(positive extends)")
    print(f"  eigenvalues of H at home     {np.array2string(eig, precision=4)} kg m^2")
    print("runtime")
    print(f"  jax {jax.__version__}, devices {[str(d) for d in jax.devices()]}")
    print(f"  XLA loop setting             {ups.xla_status()}")
    print(f"  compilation cache            {compilation_cache_status()}")
    return 0


def cmd_simulate(args) -> int:
    _enable_x64()
    import pathlib

    import jax

    import ups3s_jax as ups
    from ups3s_jax.plotting import plot_trajectory, save_figures
    from ups3s_jax.progress import ProgressBar
    from ups3s_jax.provenance import provenance
    from ups3s_jax.trajectory_io import save_trajectory, trajectory_to_csv

    sensors = ups.SensorConfig.ideal() if args.ideal_sensors else ups.SensorConfig()
    p, sensors = _parse_overrides(args.set, ups.default_params(), sensors)
    controller, gains, config = _controller_and_config(args)
    if args.seed < 0:
        raise ValueError(f"--seed = {args.seed} is not allowed: must be an integer >= 0")
    import warnings

    from ups3s_jax.simulation import check_inputs

    with warnings.catch_warnings():      # simulate says its warnings; here only refuse
        warnings.simplefilter("ignore")
        check_inputs(p, controller, gains, args.duration, sensors=sensors, config=config)
    out = _writable(pathlib.Path(args.out))
    _compiling_notice()
    bar = ProgressBar(f"simulate {controller.name}")
    extra = f"{args.duration:g} s of paper motion"
    bar.update(0, max(int(round(args.duration / config.dt)), 1), "ticks", extra=extra)
    try:
        traj = ups.simulate(p, controller, gains=gains, duration=args.duration,
                            sensors=sensors, config=config, key=jax.random.PRNGKey(args.seed),
                            progress=lambda done, total: bar.update(done, total, "ticks",
                                                                    extra=extra))
        traj.q.block_until_ready()
    finally:
        bar.finish()                     # an error or Ctrl-C starts on a line of its own
    print_summary(controller.name, traj)
    if args.conditioning and args.duration <= 1.0:
        print("conditioning: not checked (the run ends before the metric window, which starts "
              "at 1 s)")
    elif args.conditioning and bool(traj.diverged):
        print("conditioning: not checked (the rollout diverged)")
    elif args.conditioning:
        from ups3s_jax.conditioning import conditioning_line
        from ups3s_jax.simulation import check_conditioning

        print("checking conditioning (the rollout again with two twins, start yaw -1e-5 and "
              "+1e-5 rad) ...", flush=True)
        with warnings.catch_warnings():      # the step's warning was said above
            warnings.simplefilter("ignore")
            cond = check_conditioning(p, controller, gains, args.duration, sensors=sensors,
                                      config=config, key=jax.random.PRNGKey(args.seed))
        print(conditioning_line(cond))
    record = provenance(params=p, sensors=sensors, controller=controller,
                        gains=controller.default_gains() if gains is None else gains,
                        seed=args.seed, config=config, duration_s=args.duration,
                        reference="paper_motion", command=["ups3s", *sys.argv[1:]])
    npz = save_trajectory(traj, out / f"{controller.name}_trajectory.npz", record)
    if args.csv:
        print(f"wrote {trajectory_to_csv(traj, out / f'{controller.name}_trajectory.csv')}")
    pngs = save_figures(plot_trajectory(
        traj, title=f"{controller.name}, {args.duration:g} s, {args.model} plant"),
        out, prefix=f"{controller.name}_")
    print(f"wrote {npz}")
    for path in pngs:
        print(f"wrote {path}")
    return EXIT_ERROR if bool(traj.diverged) else 0


def cmd_paper(args) -> int:
    _enable_x64()
    from experiments.paper.run import paper_gains, run_paper

    if not np.isfinite(args.duration) or args.duration < 2.0:
        raise ValueError(f"--duration = {args.duration} is not allowed: must be >= 2 s")
    import warnings

    with warnings.catch_warnings():          # run_paper says its notes; here only refuse
        warnings.simplefilter("ignore")
        paper_gains(args.gains)              # a bad gains file, before any rollout
    _writable(args.out)
    print(f"ups3s paper: PID, joint-only and compound impedance on the paper motion, "
          f"{args.duration:g} s each")
    _compiling_notice("the rollouts")
    result = run_paper(args.out, args.duration, gains_files=args.gains, progress_bar=True)
    print(result["table"])
    print(f"figures and tables in {args.out}/:")
    for path in result["files"]:
        print(f"  {path}")
    return 0


def cmd_sweep(args) -> int:
    import pathlib

    if not args.distributed:
        # one shard per CPU core (ups3s_jax/runtime.py); a distributed run keeps one device per
        # process, as its launcher planned
        from ups3s_jax.runtime import use_all_cpu_cores

        use_all_cpu_cores()
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.distributed:
        from ups3s_jax.sweeps.runner import initialize_distributed

        initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    import ups3s_jax as ups
    from ups3s_jax.sweeps.options import print_summary as print_sweep_summary
    from ups3s_jax.sweeps.options import spec_from_options
    from ups3s_jax.plotting import save_figure
    from ups3s_jax.sweeps.plots import plot_distribution, plot_failure_map, plot_heatmap
    from ups3s_jax.sweeps.progress import ProgressBar
    from ups3s_jax.conditioning import ConditioningCheck
    from ups3s_jax.sweeps.runner import run_sweep
    from ups3s_jax.sweeps.spec import describe

    rank = jax.process_index()
    spec = spec_from_options(args.spec, args.grid, args.dist, args.standard_grid,
                             args.standard_mc, args.n_samples, args.seed)
    controller, gains, config = _controller_and_config(args)
    if args.refine_substeps < 0:
        raise ValueError(f"--refine-substeps = {args.refine_substeps} is not allowed: must "
                         f"be >= 0 (0: no refinement)")
    sensors = ups.SensorConfig.ideal() if args.ideal_sensors else ups.SensorConfig()
    out = _writable(pathlib.Path(args.out))
    if rank == 0:
        print(f"ups3s sweep: {controller.name}, paper motion {args.duration:g} s, "
              f"metric window from {args.t_start:g} s, chunks of {args.chunk_size}, "
              f"{len(jax.local_devices())} local device(s) x {jax.process_count()} "
              f"process(es); out {args.out}")
        print(describe(spec))
    bar = ProgressBar(f"sweep {controller.name}") if (rank == 0 and not args.no_progress) \
        else None
    try:
        result = run_sweep(spec, controller, gains, duration=args.duration, t_start=args.t_start,
                           sensors=sensors, config=config, chunk_size=args.chunk_size,
                           out_dir=out, resume=not args.restart, max_chunks=args.max_chunks,
                           progress=bar, refine_substeps=args.refine_substeps,
                           conditioning=ConditioningCheck() if args.conditioning else None,
                           on_ready=(lambda: _compiling_notice("the sweep's chunk program"))
                           if rank == 0 else None)
    finally:
        if bar is not None:
            bar.finish()
    if rank != 0:
        return 0 if result.complete else EXIT_PARTIAL
    print_sweep_summary(result)
    if result.complete:
        print(f"wrote {out / 'results.npz'} and {out / 'summary.json'} "
              f"(chunks in {out / 'chunks'})")
    else:
        print(f"partial: {int(result.done.sum())}/{result.n} samples in {out / 'chunks'}; run the "
              "same command again to resume")
    if args.plots and result.complete:
        files = [save_figure(plot_distribution({controller.name: result}),
                             out / "zc_distribution.png", 120)]
        if len(spec.grid) >= 2:
            files.append(save_figure(plot_heatmap(result), out / "zc_heatmap.png", 120))
        if len(spec.grid) >= 2 or len(spec.targets) >= 2:
            files.append(save_figure(plot_failure_map(result), out / "failure_map.png", 120))
        for f in files:
            print(f"wrote {f}")
    return 0 if result.complete else EXIT_PARTIAL


def cmd_tune(args) -> int:
    """Gradient-based gain tuning (tuning/pipeline.py); settings from defaults < --config TOML <
    flags, every value validated (key, value and what is allowed on error)."""
    _enable_x64()
    import time

    from tuning.config import TuneConfig, config_from_dict, load_config
    from tuning.pipeline import run_tune

    cfg = load_config(args.config) if args.config else TuneConfig()
    flags = {key: getattr(args, key) for key in
             ("controller", "horizon", "steps", "starts", "seed", "sensors", "grad_mode",
              "yaw", "eval_duration", "out", "checkpoint_every", "method", "max_time_s",
              "max_evals")
             if getattr(args, key) is not None}
    limits = {k: getattr(args, k) for k in ("force_max", "p_min", "saturation_max",
                                            "yaw_damping_min", "gain_margin_min")
              if getattr(args, k) is not None}
    if limits:
        flags["constraints"] = limits
    if args.free is not None:
        flags["free"] = [x.strip() for x in args.free.split(",") if x.strip()]
    if args.pid_baseline:
        flags["pid_baseline"] = True
    if args.no_pid:
        flags["pid_baseline"] = False
    if args.resume:
        flags["resume"] = True
    if args.lr is not None:
        flags["optimizer"] = {"learning_rate": args.lr}
    if args.robust is not None:
        flags["robust"] = {"samples": args.robust}
    cfg = config_from_dict(flags, "command line", base=cfg)
    _writable(cfg.out)
    t0 = time.perf_counter()
    _compiling_notice("the tuning step")
    try:
        result = run_tune(cfg, progress=not args.quiet)
    except KeyboardInterrupt:
        raise _Interrupted(f"interrupted: the checkpoints in {cfg.out} are kept; rerun the same "
                           "command with --resume to continue") from None
    print()
    print(result["table"])
    print()
    print(f"files in {cfg.out}/:")
    for path in result["files"]:
        print(f"  {path}")
    print(f"ups3s tune: {time.perf_counter() - t0:.0f} s wall")
    if result.get("status") == "failed":
        print("ups3s tune: tuning FAILED for at least one controller (see the table): no tuned "
              "gains file was written for it")
        return 1
    return 0


class _Interrupted(KeyboardInterrupt):
    def __init__(self, summary: str):
        super().__init__(summary)
        self.summary = summary


# ---------------------------------------------------------------------------------------------
# the parser


class _Parser(argparse.ArgumentParser):
    """argparse with the nearest option suggested for a wrong one (this subcommand's usage is
    printed, as argparse does for the parser that reports the error)."""

    def error(self, message):
        bad = None
        if message.startswith("unrecognized arguments:"):
            bad = message.split(":", 1)[1].split()[0].split("=")[0]
            options = [s for a in self._actions for s in a.option_strings]
        elif "invalid choice:" in message:
            bad = message.split("invalid choice:", 1)[1].split("'")[1]
            options = [c for a in self._actions if a.choices for c in a.choices]
        if bad is not None:
            near = difflib.get_close_matches(bad, options, n=1, cutoff=0.5)
            if near:
                message += f" (did you mean {near[0]}?)"
        super().error(message)


def _version() -> str:
    import ups3s_jax
    from ups3s_jax.provenance import code_version

    v = code_version()
    commit = v.get("git_commit")
    return f"ups3s {ups3s_jax.__version__}" + (f" (git {commit[:12]})" if commit else "") + \
        f", jax {v.get('jax')}"


def _add_sweep_arguments(sw, controllers, models) -> None:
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
    sw.add_argument("--controller", default="pid", choices=controllers)
    sw.add_argument("--gains", help="gains JSON (as written by 'ups3s tune'; FILE#LABEL picks "
                                    "one set of a comparison file)")
    sw.add_argument("--duration", type=float, default=20.0, help="s of the paper motion (20)")
    sw.add_argument("--t-start", type=float, default=1.0,
                    help="s, start of the metric window (default 1)")
    sw.add_argument("--ideal-sensors", action="store_true", help="no noise, no quantisation")
    sw.add_argument("--model", default="full", choices=models, help="plant model")
    sw.add_argument("--ideal-valve", action="store_true", help="spool follows u instantly")
    sw.add_argument("--substeps", type=int, default=None, help="RK4 steps per control period")
    sw.add_argument("--refine-substeps", dest="refine_substeps", type=int, default=8,
                    help="rerun diverged samples and samples the step's accuracy diagnostic "
                         "flags with this many substeps once the sweep is done (default 8; 0: "
                         "off)")
    sw.add_argument("--conditioning", action="store_true",
                    help="run every sample with two twins (start yaw -1e-5, +1e-5 rad; ~2.7x the "
                         "cost) and count the samples whose mean z_c they move by more than "
                         "0.5 %%: ill-conditioned, not determined by any step "
                         "(ups3s_jax/conditioning.py)")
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


def _add_tune_arguments(tun, controllers) -> None:
    tun.add_argument("--config", help="TOML file of settings (see tuning/config.py)")
    tun.add_argument("--controller", choices=controllers, help="default compound")
    tun.add_argument("--horizon", type=float, help="s of paper motion per tuning rollout (4)")
    tun.add_argument("--method", choices=("default", "adam", "lbfgs", "gauss-newton",
                                          "nelder-mead", "cma-es"),
                     help="tuning method (default: the measured best, docs/tuning.md)")
    tun.add_argument("--max-time", dest="max_time_s", type=float, metavar="S",
                     help="wall seconds of tuning per controller, compile excluded (15; 0: "
                          "none)")
    tun.add_argument("--max-evals", dest="max_evals", type=int, metavar="N",
                     help="objective evaluations per controller (0: no such budget)")
    tun.add_argument("--force-max", dest="force_max", type=float, metavar="N",
                     help="hard constraint: peak leg force <= N newtons")
    tun.add_argument("--p-min", dest="p_min", type=float, metavar="PA",
                     help="hard constraint: lowest chamber pressure >= PA (absolute)")
    tun.add_argument("--saturation-max", dest="saturation_max", type=float, metavar="S",
                     help="hard constraint: valve saturated for at most S seconds")
    tun.add_argument("--yaw-damping-min", dest="yaw_damping_min", type=float, metavar="ZETA",
                     help="hard constraint: damping ratio of the closed loop's yaw mode >= ZETA "
                          "(linearised at home, docs/analysis.md)")
    tun.add_argument("--gain-margin-min", dest="gain_margin_min", type=float, metavar="G",
                     help="hard constraint: simultaneous gain margin >= G (ratio; 2 = 6 dB)")
    tun.add_argument("--steps", type=int, help="Adam's steps when no budget is given (30)")
    tun.add_argument("--starts", type=int, help="multi-start: number of starts (1)")
    tun.add_argument("--lr", type=float, help="peak learning rate (0.1, log-gain units)")
    tun.add_argument("--free", help="comma-separated free gains (default: the controller's set)")
    tun.add_argument("--sensors", choices=("prototype", "ideal"), help="default prototype")
    tun.add_argument("--robust", type=int, metavar="N",
                     help="robust tuning over N fresh plant samples per step (0: nominal)")
    tun.add_argument("--grad-mode", dest="grad_mode", choices=("forward", "reverse"),
                     help="default forward")
    tun.add_argument("--eval-duration", dest="eval_duration", type=float,
                     help="s of the before/after evaluation runs (10)")
    tun.add_argument("--yaw", choices=("auto", "constraint", "rate-term"),
                     help="keep the yaw mode from ringing by the yaw-damping constraint or the "
                          "loss's yaw-rate term (auto: constraint for compound, compound_ff)")
    tun.add_argument("--pid-baseline", dest="pid_baseline", action="store_true",
                     help="also tune the PID the same way, for the table (doubles the compile "
                          "time)")
    tun.add_argument("--no-pid", dest="no_pid", action="store_true",
                     help="no PID baseline (the default)")
    tun.add_argument("--seed", type=int, help="PRNG seed (0)")
    tun.add_argument("--checkpoint-every", dest="checkpoint_every", type=int,
                     help="objective evaluations between checkpoints (5; 0: every 30 s "
                          "only); one is also written at the end and on Ctrl-C")
    tun.add_argument("--resume", action="store_true",
                     help="continue from the checkpoints in the output folder")
    tun.add_argument("--quiet", action="store_true", help="no progress bar")
    tun.add_argument("--out", help="output folder (out/tune)")


def build_parser() -> tuple[argparse.ArgumentParser, dict]:
    """(the parser, {subcommand: its parser})."""
    from ups3s_jax.control import CONTROLLERS
    from ups3s_jax.plant import MODELS

    controllers = sorted(CONTROLLERS)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an error")
    parser = _Parser(prog="ups3s", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    subs = {}
    subs["info"] = sub.add_parser("info", parents=[common], help="print the parameters, home "
                                  "leg length and static leg forces")
    sim = subs["simulate"] = sub.add_parser(
        "simulate", parents=[common], help="closed-loop rollout of the paper's motion; writes "
                                           "the trajectory (npz) and plots (PNG)")
    sim.add_argument("--controller", default="compound", choices=controllers)
    sim.add_argument("--gains", help="gains JSON (as written by 'ups3s tune'; FILE#LABEL picks "
                                     "one set of a comparison file)")
    sim.add_argument("--duration", type=float, default=10.0, help="s (default 10)")
    sim.add_argument("--model", default="full", choices=MODELS, help="plant model")
    sim.add_argument("--ideal-valve", action="store_true", help="spool follows u instantly")
    sim.add_argument("--ideal-sensors", action="store_true", help="no noise, no quantisation")
    sim.add_argument("--substeps", type=int, default=None,
                     help="RK4 steps per 1 ms control period (default: RolloutConfig's)")
    sim.add_argument("--seed", type=int, default=0, help="PRNG seed of the sensor noise (0)")
    sim.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="override a plant or sensor parameter (repeatable), e.g. "
                          "bulk_modulus=2e8, platform_com[2]=0.15, external_torque=0,0,20, "
                          "sensors.displacement_noise_std=0")
    sim.add_argument("--conditioning", action="store_true",
                     help="also run two twins (start yaw -1e-5, +1e-5 rad) and say whether mean "
                          "z_c is determined to 0.5 %% (~3x the cost; ups3s_jax/conditioning.py)")
    sim.add_argument("--csv", action="store_true",
                     help="also write the trajectory as CSV (one row per control sample)")
    sim.add_argument("--out", default="out/simulate", help="output folder")
    pap = subs["paper"] = sub.add_parser(
        "paper", parents=[common], help="reproduce the paper's experiment (Figs. 10-14, z_c "
                                        "table)")
    pap.add_argument("--duration", type=float, default=20.0, help="s per controller (default 20)")
    pap.add_argument("--gains", action="append", default=[],
                     help="tuned gains JSON for one controller (repeatable)")
    pap.add_argument("--out", default="out/paper", help="output folder")
    subs["sweep"] = sub.add_parser("sweep", parents=[common],
                                   help="Monte-Carlo / grid robustness sweep over plant "
                                        "parameters (resumable; docs/sweeps.md)")
    _add_sweep_arguments(subs["sweep"], controllers, MODELS)
    subs["tune"] = sub.add_parser("tune", parents=[common],
                                  help="gradient-based gain tuning on the paper motion; writes "
                                       "the tuned gains JSON, loss curve and before/after plots")
    _add_tune_arguments(subs["tune"], controllers)
    ana = subs["analyze"] = sub.add_parser(
        "analyze", parents=[common], help="linear analysis: modes, margins, bandwidth, Bode "
                                          "plots, step and torque-step metrics, realised "
                                          "impedance, measured FRFs (docs/analysis.md)")
    ana.add_argument("--quick", action="store_true",
                     help="hand-set compound and PID only (of the cases chosen), shorter "
                          "experiments")
    ana.add_argument("--cases", default=None,
                     help="comma-separated case labels (default all: compound, joint and pid "
                          "hand-set, the tuned compound and pid gains of benchmarks/results)")
    ana.add_argument("--sections", default="cases,along,frf,open_loop_frf",
                     help="comma-separated, any of cases (linearisation, margins, realised "
                          "impedance, steps), along (modes along the paper motion), frf "
                          "(measured frequency responses of the closed loops), open_loop_frf "
                          "(valve -> leg displacement on the nonlinear plant)")
    ana.add_argument("--no-rollouts", action="store_true",
                     help="skip the step and torque-step rollouts of the cases section")
    ana.add_argument("--quiet", action="store_true", help="no progress bar")
    ana.add_argument("--out", default="out/analysis", help="output folder")
    return parser, subs


def cmd_analyze(args) -> int:
    _enable_x64()
    from experiments.analysis.run import CASES, SECTIONS, run_study
    from ups3s_jax.progress import ProgressBar

    labels = [c.label for c in CASES]
    cases = None
    if args.cases is not None:
        cases = [c.strip() for c in args.cases.split(",") if c.strip()]
        for c in cases:
            if c not in labels:
                raise CommandError(f"--cases: {c!r} is not allowed: must be one of {labels}")
    sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
    for s in sections:
        if s not in SECTIONS:
            raise CommandError(f"--sections: {s!r} is not allowed: must be one of "
                               f"{list(SECTIONS)}")
    if not sections:
        raise CommandError(f"--sections is empty: give one or more of {list(SECTIONS)}")
    _writable(args.out)
    print("ups3s analyze: linearised sampled-data loops at home and along the paper motion, "
          "with nonlinear rollouts for comparison")
    _compiling_notice("the linearisations and rollouts")
    bar = ProgressBar("analyze", enabled=not args.quiet)

    def progress(msg, done, total):
        bar.update(done, total, "tasks", extra=msg[:70].ljust(70))

    result = run_study(args.out, quick=args.quick, progress=progress, cases=cases,
                       sections=sections, rollouts=not args.no_rollouts)
    bar.finish()
    print(result["summary"])
    print(f"files in {args.out}/:")
    for path in result["files"]:
        print(f"  {path}")
    return 0


COMMANDS = {"info": cmd_info, "simulate": cmd_simulate, "paper": cmd_paper,
            "sweep": cmd_sweep, "tune": cmd_tune, "analyze": cmd_analyze}


# ---------------------------------------------------------------------------------------------
# errors as messages


def _format_warning(message, category, filename, lineno, line=None):
    """Warnings of the model's checks (an implausible parameter, filled-in gains, ...) as one
    plain line."""
    from ups3s_jax.control import FilledGainsWarning

    kind = "note" if issubclass(category, FilledGainsWarning) else "warning"
    return f"ups3s: {kind}: {message}\n"


def describe_error(err: BaseException) -> str:
    """One line for the user: a file error names its path and what is wrong."""
    if isinstance(err, OSError):
        what = err.strerror or str(err)
        if err.filename:
            return f"{err.filename}: {what}"
        return what
    text = str(err).strip() or type(err).__name__
    return " ".join(text.split("\n")) if isinstance(err, ValueError) else \
        f"unexpected error: {type(err).__name__}: {' '.join(text.splitlines())} " \
        "(--debug shows the traceback)"


def _unraisable_hook(unraisable, _previous=sys.unraisablehook):
    """Ctrl-C that lands where Python cannot raise it - a garbage-collector callback (JAX
    registers one), a destructor, a weakref callback - is "ignored": Python printed a
    traceback there and the command went on as if nothing happened. Here the signal is sent
    again a moment later, where it interrupts the command; other such errors are shown as
    Python shows them."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) or \
            unraisable.exc_type is KeyboardInterrupt:
        import os
        import signal
        import threading

        threading.Timer(0.02, os.kill, (os.getpid(), signal.SIGINT)).start()
        return
    _previous(unraisable)


def main(argv=None) -> int:
    if sys.unraisablehook is sys.__unraisablehook__:      # not a caller's own hook
        sys.unraisablehook = _unraisable_hook
    try:
        return _main(argv)
    except KeyboardInterrupt:        # Ctrl-C before a subcommand started (imports, parsing)
        if "--debug" in (sys.argv[1:] if argv is None else argv):
            raise
        sys.stderr.write(interrupted_message())
        return EXIT_INTERRUPTED


def interrupted_message() -> str:
    """What a Ctrl-C before any subcommand started prints (nothing was computed or written)."""
    return "\nups3s: interrupted\n"


def _main(argv=None) -> int:
    import warnings

    import matplotlib

    matplotlib.use("Agg")          # the command line writes files; the library leaves it alone
    parser, subs = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        subs[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    warnings.formatwarning = _format_warning
    from ups3s_jax.control import FilledGainsWarning

    warnings.simplefilter("always", FilledGainsWarning)
    # JAX's persistent compilation cache, so that a second run loads its compiled programs
    # (ups3s_jax/runtime.py; UPS3S_COMPILATION_CACHE=0 turns it off)
    from ups3s_jax.runtime import enable_compilation_cache

    enable_compilation_cache()
    name = f"ups3s {args.command}"
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt as err:
        if args.debug:
            raise
        sys.stderr.write("\n")
        print(f"{name}: {getattr(err, 'summary', None) or 'interrupted'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - every error becomes one line (--debug: traceback)
        if args.debug:
            raise
        print(f"{name}: {describe_error(err)}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
