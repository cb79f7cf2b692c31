"""Command line: ``ups3s info | simulate | ...``.

Every subcommand runs in float64 (validation precision) unless it says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def cmd_info(args) -> int:
    _enable_x64()
    import jax
    import jax.numpy as jnp

    import ups3s_jax as ups

    from ups3s_jax.catalog import parameter_table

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
    from ups3s_jax.runtime import compilation_cache_status

    print(f"  compilation cache            {compilation_cache_status()}")
    return 0


def _parse_overrides(pairs, p, sensors=None):
    """--set NAME=VALUE (repeatable; NAME[i]=VALUE, NAME=V1,V2,V3, sensors.NAME=VALUE) ->
    (Params, SensorConfig), validated (ups3s_jax.catalog.apply_assignments)."""
    from ups3s_jax.catalog import apply_assignments

    try:
        return apply_assignments(pairs, p, sensors, plausibility="ignore")  # simulate warns
    except ValueError as err:
        raise SystemExit(f"ups3s: {err}") from None


def load_gains(path, controller):
    """``ups3s_jax.control.load_gains`` with its ValueError as a one-line exit message."""
    from ups3s_jax.control import load_gains as load

    try:
        return load(path, controller)
    except ValueError as err:
        raise SystemExit(f"ups3s: {err}") from None


def print_summary(label, traj):
    from ups3s_jax.metrics import error_report

    rep = error_report(traj, t_start=1.0)
    force = float(np.max(np.abs(np.asarray(traj.actuator_force))))
    if bool(traj.diverged):
        print(f"{label}: DIVERGED at t = {float(traj.first_bad_time):.4f} s")
        return
    for name, s in (("whole run", rep.whole_run), ("from 1 s", rep.after_transient)):
        print(f"{label} [{name}]: z_c mean {float(s.zc_mean):.3e} rad, peak {float(s.zc_peak):.3e} rad, "
              f"RMS {float(s.zc_rms):.3e} rad; yaw error peak {float(s.err_peak[2]):.3e} rad")
    print(f"{label}: peak leg force {force:.0f} N")


def cmd_simulate(args) -> int:
    _enable_x64()
    import pathlib

    import ups3s_jax as ups
    from ups3s_jax.control import get_controller
    from ups3s_jax.plotting import plot_trajectory, save_trajectory

    sensors = ups.SensorConfig.ideal() if args.ideal_sensors else ups.SensorConfig()
    p, sensors = _parse_overrides(args.set, ups.default_params(), sensors)
    controller = get_controller(args.controller)
    gains = load_gains(args.gains, controller) if args.gains else None
    config = ups.RolloutConfig(plant=ups.PlantConfig(model=args.model,
                                                     ideal_valve=args.ideal_valve))
    if args.substeps is not None:
        if args.substeps < 1:
            raise SystemExit(f"ups3s simulate: --substeps = {args.substeps} is not allowed: "
                             "must be an integer >= 1")
        config = config._replace(substeps=args.substeps)
    try:
        traj = ups.simulate(p, controller, gains=gains, duration=args.duration, sensors=sensors,
                            config=config)
    except ValueError as err:
        raise SystemExit(f"ups3s simulate: {err}") from None
    out = pathlib.Path(args.out)
    print_summary(controller.name, traj)
    npz = save_trajectory(traj, out / f"{controller.name}_trajectory.npz")
    pngs = plot_trajectory(traj, out, prefix=f"{controller.name}_",
                           title=f"{controller.name}, {args.duration:g} s, {args.model} plant")
    print(f"wrote {npz}")
    for path in pngs:
        print(f"wrote {path}")
    return 1 if bool(traj.diverged) else 0


def cmd_paper(args) -> int:
    from experiments.paper.run import run_paper

    if not np.isfinite(args.duration) or args.duration < 2.0:
        raise SystemExit(f"ups3s paper: --duration = {args.duration} is not allowed: must be >= 2 s")
    print(f"ups3s paper: PID, joint-only and compound impedance on the paper motion, "
          f"{args.duration:g} s each")
    result = run_paper(args.out, args.duration, gains_files=args.gains)
    print(result["table"])
    print(f"figures and tables in {args.out}/:")
    for path in result["files"]:
        print(f"  {path}")
    return 0


def cmd_sweep(args) -> int:
    if not getattr(args, "distributed", False):
        # one shard per CPU core (ups3s_jax/runtime.py); a distributed run keeps one device per
        # process, as its launcher planned
        from ups3s_jax.runtime import use_all_cpu_cores

        use_all_cpu_cores()
    from ups3s_jax.sweeps.command import run_command

    return run_command(args)


def _add_sweep_parser(sub) -> None:
    from ups3s_jax.sweeps.command import add_arguments

    add_arguments(sub.add_parser("sweep", help="Monte-Carlo / grid robustness sweep over plant "
                                               "parameters (resumable; docs/sweeps.md)"))


def cmd_tune(args) -> int:
    """Gradient-based gain tuning (tuning/pipeline.py); settings from defaults < --config TOML <
    flags, every value validated (key, value and what is allowed on error)."""
    _enable_x64()
    import time

    from tuning.config import TuneConfig, config_from_dict, load_config
    from tuning.pipeline import run_tune

    try:
        cfg = load_config(args.config) if args.config else TuneConfig()
        flags = {key: getattr(args, key) for key in
                 ("controller", "horizon", "steps", "starts", "seed", "sensors", "grad_mode",
                  "eval_duration", "out", "checkpoint_every") if getattr(args, key) is not None}
        if args.free is not None:
            flags["free"] = [x.strip() for x in args.free.split(",") if x.strip()]
        if args.no_pid:
            flags["pid_baseline"] = False
        if args.resume:
            flags["resume"] = True
        if args.lr is not None:
            flags["optimizer"] = {"learning_rate": args.lr}
        if args.robust is not None:
            flags["robust"] = {"samples": args.robust}
        cfg = config_from_dict(flags, "command line", base=cfg)
    except ValueError as err:
        raise SystemExit(f"ups3s tune: {err}") from None
    t0 = time.perf_counter()
    try:
        result = run_tune(cfg, progress=not args.quiet)
    except ValueError as err:       # e.g. --resume with a checkpoint of other settings
        raise SystemExit(f"ups3s tune: {err}") from None
    print()
    print(result["table"])
    print()
    print(f"files in {cfg.out}/:")
    for path in result["files"]:
        print(f"  {path}")
    print(f"ups3s tune: {time.perf_counter() - t0:.0f} s wall")
    return 0


def _add_tune_parser(sub) -> None:
    tun = sub.add_parser("tune", help="gradient-based gain tuning on the paper motion; writes "
                                      "the tuned gains JSON, loss curve and before/after plots")
    tun.add_argument("--config", help="TOML file of settings (see tuning/config.py)")
    tun.add_argument("--controller", help="pid, joint or compound (default compound)")
    tun.add_argument("--horizon", type=float, help="s of paper motion per tuning rollout (4)")
    tun.add_argument("--steps", type=int, help="optimiser steps per controller (30)")
    tun.add_argument("--starts", type=int, help="multi-start: number of starts (1)")
    tun.add_argument("--lr", type=float, help="peak learning rate (0.1, log-gain units)")
    tun.add_argument("--free", help="comma-separated free gains (default: the controller's set)")
    tun.add_argument("--sensors", help="prototype (default) or ideal")
    tun.add_argument("--robust", type=int, metavar="N",
                     help="robust tuning over N fresh plant samples per step (0: nominal)")
    tun.add_argument("--grad-mode", dest="grad_mode", help="forward (default) or reverse")
    tun.add_argument("--eval-duration", dest="eval_duration", type=float,
                     help="s of the before/after evaluation runs (10)")
    tun.add_argument("--no-pid", dest="no_pid", action="store_true",
                     help="skip the PID baseline tuned the same way")
    tun.add_argument("--seed", type=int, help="PRNG seed (0)")
    tun.add_argument("--checkpoint-every", dest="checkpoint_every", type=int,
                     help="steps between checkpoints (5)")
    tun.add_argument("--resume", action="store_true",
                     help="continue from the checkpoints in the output folder")
    tun.add_argument("--quiet", action="store_true", help="no progress bar")
    tun.add_argument("--out", help="output folder (out/tune)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ups3s", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the parameters, home leg length and static leg forces")
    sim = sub.add_parser("simulate", help="closed-loop rollout of the paper's motion; writes "
                                          "the trajectory (npz) and plots (PNG)")
    sim.add_argument("--controller", default="compound", help="pid, joint or compound")
    sim.add_argument("--gains", help="gains JSON (as written by 'ups3s tune')")
    sim.add_argument("--duration", type=float, default=10.0, help="s (default 10)")
    sim.add_argument("--model", default="full", help="plant model: full or reduced")
    sim.add_argument("--ideal-valve", action="store_true", help="spool follows u instantly")
    sim.add_argument("--ideal-sensors", action="store_true", help="no noise, no quantisation")
    sim.add_argument("--substeps", type=int, default=None,
                     help="RK4 steps per 1 ms control period (default: RolloutConfig's)")
    sim.add_argument("--set", action="append", metavar="NAME=VALUE",
                     help="override a plant or sensor parameter (repeatable), e.g. "
                          "bulk_modulus=2e8, platform_com[2]=0.15, external_torque=0,0,20, "
                          "sensors.displacement_noise_std=0")
    sim.add_argument("--out", default="out/simulate", help="output folder")
    pap = sub.add_parser("paper", help="reproduce the paper's experiment (Figs. 10-14, z_c table)")
    pap.add_argument("--duration", type=float, default=20.0, help="s per controller (default 20)")
    pap.add_argument("--gains", action="append", default=[],
                     help="tuned gains JSON for one controller (repeatable)")
    pap.add_argument("--out", default="out/paper", help="output folder")
    _add_sweep_parser(sub)
    _add_tune_parser(sub)
    return parser


COMMANDS = {"info": cmd_info, "simulate": cmd_simulate, "paper": cmd_paper}
COMMANDS["sweep"] = cmd_sweep
COMMANDS["tune"] = cmd_tune


def _format_warning(message, category, filename, lineno, line=None):
    """Warnings of the model's checks (an implausible parameter, ...) as one plain line."""
    return f"ups3s: warning: {message}\n"


def main(argv=None) -> int:
    import warnings

    warnings.formatwarning = _format_warning
    args = build_parser().parse_args(argv)
    # JAX's persistent compilation cache, so that a second run loads its compiled programs
    # (ups3s_jax/runtime.py; UPS3S_COMPILATION_CACHE=0 turns it off)
    from ups3s_jax.runtime import enable_compilation_cache

    enable_compilation_cache()
    return COMMANDS[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
