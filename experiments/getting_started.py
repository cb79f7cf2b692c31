"""Getting started: simulate -> tune -> sweep -> analyse, on short horizons (154 s of CPU time,
compiles included, in one run on the 2-core development machine; 127-144 s wall before the
linear analysis was added to step 4, on a lightly shared machine). Run from the repository
root:

    python experiments/getting_started.py [--out out/getting_started]

Each step prints what it did; the files land in ``--out``. The long versions of each step are
the commands ``ups3s simulate | tune | sweep`` (README.md) and docs/tuning.md, docs/sweeps.md.

1. simulate: the compound impedance controller on the paper motion (docs/model.md section 8),
   hand-set gains, a 3 s run; the tracking errors over the whole run and from 1 s.
2. tune: a few Adam steps on the compound controller's gains, gradients through the whole closed
   loop (ideal sensors: a smooth, deterministic loss); before/after losses. Six steps on 1.5 s
   show the mechanics, not a good tuning: in one run (below) they lowered the tuning loss
   71.45 -> 44.39 yet raised the sweep's median mean z_c from 2.16e-3 to 5.49e-3 rad (the
   sweep adds sensor noise, other plants and a later window); ``ups3s tune`` (30 steps, 4 s, docs/tuning.md) is the real
   thing, and step 3 is how to check a tuning before trusting it.
3. sweep: the tuned and the hand-set gains on the same Monte-Carlo plant samples of the
   project's plant-uncertainty table (``ups3s_jax/sweeps/uncertainty.py``).
4. analyse: z_c binned against the command speed (Fig. 14) of the step-1 run, the spread of
   the per-sample statistics over the sweep (``ups3s_jax.metrics``, ``SweepResult``), and the
   linear analysis (``ups3s_jax.analysis``, docs/analysis.md): the closed loop of the hand-set
   and of the tuned gains linearised at home, its modes, stability and gain margin. ``ups3s
   analyze`` is the full study (margins, bandwidths, steps, FRFs). The parameter sensitivity
   of docs/sweeps.md (``sweeps.sensitivity``) belongs here too, but its reverse pass through
   the compound loop compiles for minutes, too long for a first example.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)  # float64 for validation

import numpy as np  # noqa: E402

import ups3s_jax as ups  # noqa: E402
import ups3s_jax.sweeps as sw  # noqa: E402
from ups3s_jax.control import gains_to_dict, get_controller  # noqa: E402
from ups3s_jax.io import atomic_write_text  # noqa: E402
from ups3s_jax.provenance import provenance  # noqa: E402
from ups3s_jax.sweeps import uncertainty  # noqa: E402

CONTROLLER = "compound"


def simulate_step(duration: float = 3.0):
    """1. One closed-loop rollout with the hand-set gains."""
    p = ups.default_params()
    traj = ups.simulate(p, CONTROLLER, duration=duration)
    report = ups.error_report(traj, t_start=1.0)
    for label, s in (("whole run", report.whole_run), ("from 1 s", report.after_transient)):
        print(f"  [{label}] z_c mean {float(s.zc_mean):.3e} rad, peak {float(s.zc_peak):.3e} rad,"
              f" yaw error peak {float(s.err_peak[2]):.3e} rad")
    print(f"  peak leg force {float(np.max(np.abs(np.asarray(traj.actuator_force)))):.0f} N")
    return traj


def tune_step(steps: int = 6, horizon: float = 1.5):
    """2. Gradient-based tuning of the controller's gains (nominal plant, ideal sensors)."""
    from tuning import Tuner, make_problem

    problem = make_problem(CONTROLLER, horizon=horizon, sensors="ideal")
    result = Tuner(problem, total_steps=steps, n_starts=1).run()
    losses = np.asarray(result.history["loss"])[:, 0]
    print(f"  loss {losses[0]:.4g} (hand-set) -> best {result.best_loss:.4g} after {steps} "
          f"steps, {result.wall_s:.0f} s wall (compile included)")
    return result.best_gains


def sweep_step(gains, n_samples: int = 8, duration: float = 2.0):
    """3. The hand-set and the tuned gains on the same plant samples (load rows of the table)."""
    spec = sw.SweepSpec(distributions=uncertainty.distributions("load"), n_samples=n_samples,
                        seed=0)
    results = {}
    for label, g in (("hand-set", None), ("tuned", gains)):
        results[label] = sw.run_sweep(spec, CONTROLLER, g, duration=duration, t_start=1.0,
                                      chunk_size=n_samples, refine_substeps=0)
    return results


def analyse_step(traj, results: dict, gains):
    """4. z_c against command speed for the step-1 run, the spread over the sweep, and the
    linear analysis at home of the hand-set and the tuned gains."""
    binned = ups.binned_error_vs_speed(traj, n_bins=5, t_start=1.0)
    print("  z_c from 1 s by command speed v_c (Fig. 14):")
    for c, n, z in zip(np.asarray(binned.centers), np.asarray(binned.count),
                       np.asarray(binned.zc_mean)):
        print(f"    v_c {c:.3f} rad/s: mean z_c {z:.3e} rad ({int(n)} samples)")
    table = {"binned": {"centers_rad_s": np.asarray(binned.centers).tolist(),
                        "zc_mean_rad": np.asarray(binned.zc_mean).tolist()}}
    for label, res in results.items():
        zc = res.metrics["zc_mean"][~res.diverged]
        table[label] = {"n": int(res.n), "diverged": int(res.diverged.sum()),
                        "zc_mean_median_rad": float(np.median(zc)) if zc.size else None,
                        "zc_mean_worst_rad": float(np.max(zc)) if zc.size else None}
        print(f"  {label:8s}: mean z_c from 1 s, median {table[label]['zc_mean_median_rad']:.3e}"
              f" rad, worst {table[label]['zc_mean_worst_rad']:.3e} rad over {zc.size} "
              f"samples ({table[label]['diverged']} diverged)")
    table["linear"] = analyse_linear({"hand-set": None, "tuned": gains})
    return table


def analyse_linear(gains_by_label: dict) -> dict:
    """The sampled-data closed loop linearised at home (``ups3s_jax.analysis``, docs/analysis.md)
    for each {label: gains} (None: hand-set): its mechanical modes (frequency, damping), its
    spectral radius (< 1: stable) and its simultaneous gain margin (the factor on all three
    valve commands at which it loses stability). ``ups3s analyze`` is the full study."""
    from ups3s_jax import analysis
    from ups3s_jax.analysis.frequency import gain_margin_from_parts

    ctrl = get_controller(CONTROLLER)
    p = ups.default_params()
    out = {}
    for label, gains in gains_by_label.items():
        gains = ctrl.default_gains() if gains is None else gains
        parts = analysis.linearize_loop(p, ctrl, gains)
        mech = [m for m in analysis.modes(parts.closed)
                if m.label in ("roll", "pitch", "yaw", "roll/pitch") and 0.1 < m.frequency_hz < 200]
        rho = float(analysis.spectral_radius(parts.closed.A))
        margin = float(gain_margin_from_parts(parts))
        out[label] = {"spectral_radius": rho, "simultaneous_gain_margin": margin,
                      "modes": [{"label": m.label, "frequency_hz": m.frequency_hz,
                                 "damping": m.damping} for m in mech]}
        print(f"  {label:8s}: linearised at home, spectral radius {rho:.4f}, gain margin "
              f"{margin:.3g} ({20 * np.log10(margin):.1f} dB); modes "
              + ", ".join(f"{m.label} {m.frequency_hz:.3g} Hz / {m.damping:.2f}" for m in mech))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/getting_started", help="output folder")
    parser.add_argument("--steps", type=int, default=6, help="tuning steps (6)")
    parser.add_argument("--samples", type=int, default=8, help="sweep samples (8)")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print("1. simulate")
    traj = simulate_step()
    print("2. tune")
    gains = tune_step(args.steps)
    print("3. sweep")
    results = sweep_step(gains, args.samples)
    print("4. analyse")
    table = analyse_step(traj, results, gains)
    table["tuned_gains"] = gains_to_dict(gains)
    table["provenance"] = provenance(params=ups.default_params(),
                                     controller=get_controller(CONTROLLER), gains=gains, seed=0,
                                     config={"steps": args.steps, "samples": args.samples})
    path = atomic_write_text(out / "getting_started.json",
                             json.dumps(table, indent=2, default=float) + "\n")
    print(f"wrote {path} ({time.perf_counter() - t0:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
