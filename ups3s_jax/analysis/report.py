"""``run_analysis``: the linear-analysis study behind ``ups3s analyze`` (docs/analysis.md).

For each case (a controller and a gains set) it linearises the sampled-data loop at home and
writes: the mode tables (open loop, closed loop; at home and at points along the paper motion),
margins and bandwidth, Bode plots and their data, attitude-step and torque-step metrics with
the realised stiffness and damping against the commanded ones, and the nonlinear loop's
measured frequency responses over the linear predictions. Files go to ``out_dir``; the return
value holds the summary text and the list of files.
"""

from __future__ import annotations

import io
import json
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..control import get_controller, load_gains
from ..dynamics import mass_matrix
from ..io import atomic_write_text
from ..params import Params, default_params, home_attitude
from ..plotting import save_figure
from ..provenance import code_version
from ..references import paper_motion
from ..simulation import control_times
from . import experiments as ex
from .frequency import (bandwidth_from_closed, classical_margins, gain_margin_from_parts,
                        loop_at_a_time, loop_transfer, reference_response,
                        yaw_damping_from_closed, frequency_response)
from .linearize import discretize, linearize_loop, linearize_plant
from .response import identify_dynamic_stiffness
from .modes import locked_valve_modes, modes, modes_table
from .plots import bode_figure, frf_figure, step_figure

__all__ = ["run_analysis", "HAND_SET_CASES", "Case"]

class Case:
    """One analysed loop: ``label``, controller family ``controller``, and ``gains``: None
    (hand-set) or a gains file (``path`` or ``path#label``)."""

    def __init__(self, label: str, controller: str, gains: str | None = None):
        self.label, self.controller, self.gains = label, controller, gains

    def build(self, dt: float = 1e-3):
        ctrl = get_controller(self.controller, dt)
        g = ctrl.default_gains() if self.gains is None else load_gains(self.gains, ctrl)
        return ctrl, jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), g)


# jitted once per loop shape: called eagerly, each call would trace and compile its
# bisection loops again (a new closure per call)
_gain_margin = jax.jit(gain_margin_from_parts)
_bandwidth = jax.jit(bandwidth_from_closed, static_argnums=(1,))
_yaw_damping = jax.jit(yaw_damping_from_closed)
_reference_response = jax.jit(reference_response)
_loop_transfer = jax.jit(loop_transfer)
_frequency_response = jax.jit(frequency_response)

SECTIONS = ("cases", "along", "frf", "open_loop_frf")

HAND_SET_CASES = (
    Case("compound hand-set", "compound"),
    Case("joint hand-set", "joint"),
    Case("pid hand-set", "pid"),
)


def _slug(label: str) -> str:
    return label.replace(" ", "_").replace("-", "_")


def _mode_rows(mode_list, keep=lambda m: True):
    return [dict(frequency_hz=m.frequency_hz, damping=m.damping, label=m.label,
                 s_real=float(np.real(m.s)) if np.isfinite(abs(m.s)) else None,
                 s_imag=float(np.imag(m.s)) if np.isfinite(abs(m.s)) else None)
            for m in mode_list if keep(m)]


def _main_modes(mode_list):
    """The modes that matter for tracking: the oscillatory or real modes with a mechanical label
    below 200 Hz (the spool, delay and slow pressure modes are in the full tables)."""
    return [m for m in mode_list if m.label in ("roll", "pitch", "yaw", "roll/pitch")
            and 0.1 < m.frequency_hz < 200]


def _fmt_modes(mode_list) -> str:
    return ", ".join(f"{m.label} {m.frequency_hz:.3g} Hz / {m.damping:.2f}"
                     for m in _main_modes(mode_list))


def _count_tasks(cases, sections, rollouts):
    n = 1
    if "cases" in sections:
        n += len(cases) * (2 if rollouts else 1)
    if "along" in sections:
        n += len(cases)
    if "frf" in sections:
        n += len(cases)
    if "open_loop_frf" in sections:
        n += 1
    return n


def _frf_agreement(d, f_split: float = 10.0) -> dict:
    """How a measured FRF (dict of f, H, coherence, linear) agrees with its linear prediction:
    the largest magnitude (dB) and phase (deg) differences below and above ``f_split`` Hz, and
    the lowest coherence."""
    f = np.asarray(d["f"])
    h, lin, coh = (np.asarray(d[k]) for k in ("H", "linear", "coherence"))
    mag = 20 * np.log10(np.abs(h) / np.abs(lin))
    ph = np.degrees(np.angle(h / lin))
    lo, hi = f <= f_split, f > f_split
    out = dict(min_coherence=float(np.min(coh)),
               min_coherence_low=float(np.min(coh[lo])) if lo.any() else np.nan)
    for name, m in (("low", lo), ("high", hi)):
        out[f"max_mag_db_{name}"] = float(np.max(np.abs(mag[m]))) if m.any() else np.nan
        out[f"max_phase_deg_{name}"] = float(np.max(np.abs(ph[m]))) if m.any() else np.nan
    k = int(np.argmax(np.abs(mag)))
    out.update(worst_mag_db=float(mag[k]), worst_f_hz=float(f[k]))
    return out


def run_analysis(out_dir="out/analysis", cases=HAND_SET_CASES, p: Params | None = None,
                 quick: bool = False, progress: Callable | None = print,
                 sections=SECTIONS, equilibrium: bool = True,
                 rollouts: bool = True) -> dict:
    """Run the study and write its files. ``cases``: Case values (default the hand-set
    compound, joint-only and PID; ``experiments/analysis/run.py`` adds the tuned gains of
    benchmarks/results). ``quick``: the hand-set compound and PID cases only (of those given),
    shorter experiments (a smoke run). ``sections``: any of "cases" (per-case linearisation,
    margins, realised impedance, steps, torque steps), "along" (modes along the paper motion),
    "frf" (measured frequency responses of the nonlinear closed loops), "open_loop_frf" (the
    plant's, valve -> leg displacement, on the nonlinear rollout); tables are rewritten after
    every case, so a long run can be read as it goes. ``equilibrium``: passed to
    ``linearize_loop``; ``rollouts`` False skips the step and torque experiments of the cases.
    ``progress``: called as ``progress(message, done, total)`` before each task (None: quiet).
    Returns dict(summary=str, files=[paths], results=dict)."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = default_params(jnp.float64) if p is None else p
    if quick:
        chosen = tuple(c for c in cases if c.label in ("compound hand-set", "pid hand-set"))
        cases = chosen or tuple(cases)[:1]
    total = _count_tasks(cases, sections, rollouts)
    done = [0]

    def say(msg):
        if progress is not None:
            progress(msg, done[0], total)
        done[0] += 1

    files: list[pathlib.Path] = []
    results: dict = {"cases": {}}
    t_all = time.perf_counter()

    def remember(path):
        path = pathlib.Path(path)
        if path not in files:
            files.append(path)
        return path

    version = code_version()
    stamp = (f"\n_Written by ups3s {version['ups3s']} (commit {version['git_commit'] or 'unknown'}, "
             f"jax {version['jax']}); the plant, gains and settings of this run are in "
             f"analysis.json's provenance._\n")

    def write(name, text):
        # markdown tables carry a provenance line; CSVs stay plain tables (analysis.json
        # beside them holds the full record)
        if name.endswith(".md"):
            text = text.rstrip("\n") + "\n" + stamp
        return remember(atomic_write_text(out / name, text))

    def save(fig, name):
        remember(save_figure(fig, out / name, 110, bbox_inches=None))

    def write_csv(name, columns, header):
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack(columns), delimiter=",", header=header, comments="")
        write(name, buf.getvalue())

    # ---- open loop at home
    say("linearising the plant at home (open loop)")
    plant = linearize_plant(p)
    ol = modes(plant)
    p_nc = p.replace(coulomb_friction=jnp.zeros_like(p.coulomb_friction))
    ol_nc = modes(linearize_plant(p_nc))
    hand, _ = locked_valve_modes(p)
    results["open_loop"] = dict(modes=_mode_rows(ol), modes_without_coulomb=_mode_rows(ol_nc),
                                hand_calculation_hz=hand.tolist())
    results["provenance"] = _provenance(p, cases, quick=quick, sections=list(sections),
                                        equilibrium=equilibrium, rollouts=rollouts)
    text = ["# Modes at home (static equilibrium)", "",
            "Open loop, default plant:", "", modes_table(ol), "",
            "Open loop without Coulomb friction (F_c = 0):", "", modes_table(ol_nc), "",
            "Locked-valve hand calculation (docs/analysis.md section 2): "
            + ", ".join(f"{f:.4g} Hz" for f in hand), ""]

    freq = np.logspace(-1, np.log10(499.0), 600)
    plant_d = discretize(plant, 1e-3)
    g_ol = np.asarray(frequency_response(plant.select(inputs=("u1",), outputs=(
        "x1_1", "x1_2", "x1_3")), jnp.asarray(freq)))[:, :, 0]
    g_old = np.asarray(frequency_response(plant_d.select(inputs=("u1",), outputs=(
        "x1_1", "x1_2", "x1_3")), jnp.asarray(freq)))[:, :, 0]
    save(bode_figure(freq, {"u1 -> x1_1": g_ol[:, 0], "u1 -> x1_2": g_ol[:, 1],
                            "u1 -> x1_1 (ZOH, 1 kHz)": g_old[:, 0]},
                     "open loop at home: valve 1 input -> leg displacements", "m"),
         "bode_open_loop.png")
    write_csv("bode_open_loop.csv", [freq, np.abs(g_ol), np.degrees(np.angle(g_ol))],
              "f_hz,mag_x1_1,mag_x1_2,mag_x1_3,phase_x1_1_deg,phase_x1_2_deg,phase_x1_3_deg "
              "(continuous plant; m per valve unit)")
    h_diag = np.asarray(mass_matrix(home_attitude(p), p)).diagonal()

    margin_rows, step_rows, torque_rows, impedance_rows, frf_rows = [], [], [], [], []

    def write_tables():
        lines = ["# Margins, bandwidth and yaw damping at home (sampled-data linearisation)", "",
                 "| case | valve-1 loop GM (dB) | at (Hz) | PM (deg) | crossover (Hz) | "
                 "all-valves GM | BW roll (Hz) | BW yaw (Hz) | yaw damping | mechanical modes |",
                 "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for label, m1, gm, bw, zy, cl in margin_rows:
            lines.append(f"| {label} | {m1['gain_margin_db']:.1f} | "
                         f"{m1['phase_crossover_hz']:.3g} | "
                         f"{m1['phase_margin_deg']:.1f} | {m1['gain_crossover_hz']:.3g} | "
                         f"{gm:.3g} | {bw[0]:.3g} | {bw[2]:.3g} | {zy:.3f} | {_fmt_modes(cl)} |")
        lines += ["", "# Realised against commanded impedance at home (dynamic stiffness "
                  "K(jw) = 1 / (torque -> attitude) of the linearisation; the servo model "
                  "K(s) = k_ii / (s (s + a)) + k_i / (s + a) + k_inf + c s + H s^2 fitted up "
                  "to 5 Hz)", "",
                  "| case | axis | commanded K / C | K(0) (N m/rad) | k_i (N m/(rad s)) | "
                  "a (1/s) | k_inf (N m/rad) | c (N m s/rad) | k_ii (N m/(rad s^2)) | "
                  "misfit to 5 / 20 Hz | K-C reading: C (N m s/rad), valid to (Hz) | "
                  "|K| at 0.1 / 1 / 10 Hz |",
                  "|---|---|---|---:|---:|---:|---:|---:|---:|---|---|---|"]
        for label, axis, cmd, ds, mags in impedance_rows:
            m = ds.model
            kii = f"{m.k_ii:.3g}" if m.double_integral else "-"
            lines.append(f"| {label} | {axis} | {cmd} | {ds.static_stiffness:.3g} | "
                         f"{m.k_i:.3g} | {m.leak:.3g} | {m.k_inf:.3g} | {m.c:.3g} | {kii} | "
                         f"{100 * m.err_fit:.1f} / {100 * m.err_20hz:.1f} % | "
                         f"{ds.low_frequency_damping:.3g}, {ds.kc_band_hz:.2g} | "
                         + " / ".join(f"{x:.3g}" for x in mags) + " |")
        lines += ["", "# Attitude steps of 1 mrad (nonlinear rollout; linearisation in brackets)",
                  "", "| case | axis | rise time (ms) | overshoot (%) | settling 2 % (ms) | "
                  "steady-state error (%) |", "|---|---|---:|---:|---:|---:|"]
        for label, axis, st in step_rows:
            n, li = st["nonlinear"], st["linear"]
            lines.append(f"| {label} | {axis} | "
                         f"{1e3 * n.rise_time:.1f} [{1e3 * li.rise_time:.1f}] | "
                         f"{100 * n.overshoot:.1f} [{100 * li.overshoot:.1f}] | "
                         f"{_ms(n.settling_time)} [{_ms(li.settling_time)}] | "
                         f"{100 * n.steady_state_error:.2f} [{100 * li.steady_state_error:.2f}] |")
        lines += ["", "# External torque steps at home: deflection, recovery, static stiffness",
                  "", "| case | axis | torque (N m) | peak (mrad) [lin] | final (mrad) [lin] | "
                  "recovery (ms) | static K (N m/rad) [lin] | K-C fit K / C / R^2 |",
                  "|---|---|---:|---:|---:|---:|---:|---|"]
        for label, axis, torque, ts in torque_rows:
            lines.append(
                f"| {label} | {axis} | {torque:g} | "
                f"{1e3 * ts.peak:.4g} [{1e3 * ts.linear_peak:.4g}] | "
                f"{1e3 * ts.final:.3g} [{1e3 * ts.linear_final:.3g}] | "
                f"{_ms(ts.recovery_time)} | "
                f"{ts.static_stiffness:.3g} [{ts.linear_static_stiffness:.3g}] | "
                f"{ts.fit.stiffness:.3g} / {ts.fit.damping:.3g} / {ts.fit.r2:.2g} |")
        if frf_rows:
            lines += ["", "# Measured (nonlinear multisine) against linear frequency responses",
                      "", "| case | response | peak input | min coherence | max mag diff <= 10 "
                      "Hz (dB) | max phase diff <= 10 Hz (deg) | max mag diff > 10 Hz (dB) | "
                      "max phase diff > 10 Hz (deg) | worst (dB at Hz) |",
                      "|---|---|---:|---:|---:|---:|---:|---:|---|"]
            for label, what, amp, a in frf_rows:
                lines.append(f"| {label} | {what} | {amp} | {a['min_coherence']:.3f} | "
                             f"{a['max_mag_db_low']:.2f} | {a['max_phase_deg_low']:.1f} | "
                             f"{a['max_mag_db_high']:.2f} | {a['max_phase_deg_high']:.1f} | "
                             f"{a['worst_mag_db']:+.2f} at {a['worst_f_hz']:.3g} |")
        table = "\n".join(lines) + "\n"
        write("tables.md", table)
        return table

    def frf_csv(name, d, columns=None):
        h, lin = np.asarray(d["H"]), np.asarray(d["linear"])
        write_csv(name, [d["f"], np.abs(h), np.degrees(np.angle(h)), np.asarray(d["coherence"]),
                         np.abs(lin), np.degrees(np.angle(lin))],
                  "f_hz,mag_measured,phase_measured_deg,coherence,mag_linear,phase_linear_deg")

    # ---- per case
    ref_bode = {}
    steps_fig, torque_fig = {}, {}
    parts_by_case = {}
    f_imp = np.concatenate([[0.0], np.logspace(-3, np.log10(400.0), 500)])
    for case in (cases if "cases" in sections else ()):
        t0 = time.perf_counter()
        say(f"{case.label}: linearising the closed loop")
        ctrl, gains = case.build()
        parts = linearize_loop(p, ctrl, gains, equilibrium=equilibrium)
        parts_by_case[case.label] = (ctrl, gains, parts)
        cl = modes(parts.closed)
        L = _loop_transfer(parts, jnp.asarray(freq))
        lat = np.asarray(loop_at_a_time(L))
        m1 = classical_margins(freq, lat[:, 0])
        gm = float(_gain_margin(parts))
        bw = [float(_bandwidth(parts.closed, a)) for a in range(3)]
        zeta_yaw = float(_yaw_damping(parts.closed))
        t_ref = np.asarray(_reference_response(parts.closed, jnp.asarray(freq)))
        ref_bode[case.label] = t_ref
        res = dict(modes=_mode_rows(cl), loop_valve1=m1, simultaneous_gain_margin=gm,
                   bandwidth_hz=dict(zip(("roll", "pitch", "yaw"), bw)),
                   yaw_damping_ratio=zeta_yaw, realised_impedance={})
        text += [f"Closed loop, {case.label}:", "", modes_table(cl), ""]
        margin_rows.append((case.label, m1, gm, bw, zeta_yaw, cl))
        for ai, axis in ((0, "roll"), (2, "yaw")):
            g = np.asarray(_frequency_response(parts.closed.select(
                inputs=(("tau_x", "tau_y", "tau_z")[ai],), outputs=(axis,)),
                jnp.asarray(f_imp)))[:, 0, 0]
            with np.errstate(divide="ignore"):
                kdyn = 1.0 / g
            ds = identify_dynamic_stiffness(f_imp, kdyn, float(h_diag[ai]))
            mags = [float(np.abs(np.interp(fx, f_imp, kdyn.real) + 1j * np.interp(
                fx, f_imp, kdyn.imag))) for fx in (0.1, 1.0, 10.0)]
            cmd = "-"
            if hasattr(gains, "K"):
                cmd = (f"{float(np.asarray(gains.K)[ai]):.3g} / "
                       f"{float(np.asarray(gains.C)[ai]):.3g}")
            impedance_rows.append((case.label, axis, cmd, ds, mags))
            res["realised_impedance"][axis] = dict(
                ds._asdict(), model=dict(ds.model._asdict(), static=ds.model.static,
                                         double_integral=ds.model.double_integral),
                abs_k_at_0p1_1_10_hz=mags, commanded=cmd)
            write_csv(f"dynamic_stiffness_{_slug(case.label)}_{axis}.csv",
                      [f_imp, kdyn.real, kdyn.imag],
                      "f_hz,re_K_N_m_per_rad,im_K_N_m_per_rad (1 / (tau -> attitude) of the "
                      "linearised sampled-data loop at home)")

        if rollouts:
            say(f"{case.label}: attitude steps and torque steps (nonlinear rollouts)")
        dur = 1.0 if quick else 2.0
        for axis, size in (((0, 1e-3), (2, 1e-3)) if rollouts else ()):
            st = ex.attitude_step(p, ctrl, gains, axis, size, 0.1, dur, parts)
            step_rows.append((case.label, ("roll", "pitch", "yaw")[axis], st))
            if axis == 0:
                steps_fig[case.label] = (st["t"], st["q"], st["q_linear"])
        for axis, torque in (((0, 100.0), (2, 20.0)) if rollouts else ()):
            ts = ex.torque_step(p, ctrl, gains, axis, torque, 0.1, dur, parts)
            torque_rows.append((case.label, ("roll", "pitch", "yaw")[axis], torque, ts))
            if axis == 0:
                torque_fig[case.label] = (ts.t, ts.q, ts.q_linear)
        res["steps"] = {r[1]: r[2]["nonlinear"]._asdict() for r in step_rows
                        if r[0] == case.label}
        res["steps_linear"] = {r[1]: r[2]["linear"]._asdict() for r in step_rows
                               if r[0] == case.label}
        res["torque_steps"] = {
            r[1]: dict(torque=r[2], peak=r[3].peak, final=r[3].final,
                       recovery_time=r[3].recovery_time, static_stiffness=r[3].static_stiffness,
                       fit_stiffness=r[3].fit.stiffness, fit_damping=r[3].fit.damping,
                       fit_r2=r[3].fit.r2, linear_peak=r[3].linear_peak,
                       linear_final=r[3].linear_final,
                       linear_static_stiffness=r[3].linear_static_stiffness)
            for r in torque_rows if r[0] == case.label}
        res["wall_s"] = time.perf_counter() - t0
        results["cases"][case.label] = res
        write_tables()
        write("modes_home.md", "\n".join(text) + "\n")

    # ---- closed-loop Bode (reference -> attitude)
    if "cases" in sections and ref_bode:
        for axis, name in ((0, "roll"), (2, "yaw")):
            save(bode_figure(freq, {k: v[:, axis, axis] for k, v in ref_bode.items()},
                             f"closed loop at home: reference {name} -> {name}"),
                 f"bode_closed_loop_{name}.png")
        header = "f_hz," + ",".join(f"{_slug(k)}_{a}_{q}" for k in ref_bode for a in
                                    ("roll", "yaw") for q in ("mag", "phase_deg"))
        cols = [freq]
        for v in ref_bode.values():
            for axis in (0, 2):
                cols += [np.abs(v[:, axis, axis]), np.degrees(np.angle(v[:, axis, axis]))]
        write_csv("bode_closed_loop.csv", cols, header)
        if steps_fig:
            save(step_figure(steps_fig, "1 mrad roll reference step", "roll (rad)"),
                 "step_roll.png")
            save(step_figure(torque_fig, "100 N m roll torque step", "roll deflection (rad)"),
                 "torque_step_roll.png")

    def case_parts(case):
        if case.label not in parts_by_case:
            ctrl, gains = case.build()
            parts_by_case[case.label] = (ctrl, gains, linearize_loop(p, ctrl, gains,
                                                                     equilibrium=equilibrium))
        return parts_by_case[case.label]

    # ---- modes along the paper motion
    times = (0.0, 2.5, 5.0) if quick else (0.0, 2.5, 5.0, 7.5, 9.5)
    duration = ex.RECORD_TICKS * 1e-3
    along_text = ["# Modes along the paper motion (frozen-time linearisations of the closed "
                  "loop at points of its nonlinear rollout, ideal sensors)", "",
                  "| case | t (s) | open-loop mechanical modes (f_n / damping) | closed-loop "
                  "mechanical modes (f_n / damping) | closed-loop yaw damping | all-valves GM |",
                  "|---|---:|---|---|---:|---:|"]
    results["along_paper_motion"] = {}
    for case in (cases if "along" in sections else ()):
        say(f"{case.label}: modes along the paper motion")
        ctrl, gains, _ = case_parts(case)
        ref = paper_motion(control_times(duration, 1e-3, jnp.float64))
        pts = ex.points_along(p, ctrl, gains, ref, times)
        rows = []
        for tk, parts_k in pts:
            ol_k, cl_k = modes(parts_k.plant), modes(parts_k.closed)
            zy = float(_yaw_damping(parts_k.closed))
            gmk = float(_gain_margin(parts_k))
            along_text.append(f"| {case.label} | {tk:g} | {_fmt_modes(ol_k)} | "
                              f"{_fmt_modes(cl_k)} | {zy:.3f} | {gmk:.3g} |")
            rows.append(dict(t=tk, open_loop=_mode_rows(_main_modes(ol_k)),
                             closed_loop=_mode_rows(_main_modes(cl_k)),
                             yaw_damping_ratio=zy, simultaneous_gain_margin=gmk))
        results["along_paper_motion"][case.label] = rows
        write("modes_paper_motion.md", "\n".join(along_text) + "\n")

    # ---- nonlinear FRFs against the linear predictions
    periods = 2 if quick else 4
    frf_results = {}

    def keep(key, d):
        frf_results[key] = {k: (np.asarray(v).tolist() if not np.iscomplexobj(v) else
                                dict(re=np.real(v).tolist(), im=np.imag(v).tolist()))
                            for k, v in d.items()}

    for case in (cases if "frf" in sections else ()):
        say(f"{case.label}: measured frequency responses (multisine rollouts)")
        ctrl, gains, parts = case_parts(case)
        slug = _slug(case.label)
        for axis, name in ((0, "roll"), (2, "yaw")):
            meas = {}
            for amp in (2e-4, 2e-3):
                d = ex.reference_frf(p, ctrl, gains, axis, amp, 0.5, 40.0, 2.0, periods,
                                     parts=parts)
                meas[f"{amp:g} rad peak"] = d
                keep(f"{case.label} reference {name} {amp:g}", d)
                frf_rows.append((case.label, f"reference {name} -> {name}", f"{amp:g} rad",
                                 _frf_agreement(d)))
                frf_csv(f"frf_{slug}_{name}_{amp:g}.csv", d)
            save(frf_figure(meas, f"{case.label}: reference {name} -> {name}, nonlinear vs "
                                  "linear"), f"frf_{slug}_{name}.png")
        d = ex.torque_frf(p, ctrl, gains, 0, 100.0, 0.5, 40.0, 2.0, periods, parts=parts)
        keep(f"{case.label} torque roll 100", d)
        frf_rows.append((case.label, "torque roll -> roll", "100 N m", _frf_agreement(d)))
        frf_csv(f"frf_{slug}_torque_roll.csv", d)
        save(frf_figure({"100 N m peak": d}, f"{case.label}: external roll torque -> roll "
                        "(compliance), nonlinear vs linear"), f"frf_{slug}_torque_roll.png")
        write_tables()
    if "open_loop_frf" in sections:
        say("open loop: valve 1 -> leg displacements (multisine rollouts)")
        meas = {}
        for amp in (0.0005, 0.005, 0.05):
            d = ex.valve_frf(p, amp, 0, 0.5, 100.0, 2.0, periods)
            keep(f"open loop valve 1 {amp:g}", d)
            d1 = dict(f=d["f"], H=d["H"][:, 0], coherence=d["coherence"][:, 0],
                      linear=d["linear"][:, 0])
            meas[f"u1 -> x1_1, {amp:g} peak"] = d1
            frf_rows.append(("open loop", "valve 1 -> leg 1", f"{amp:g}", _frf_agreement(d1)))
            # against the linear model run through the same experiment (experiments.valve_frf)
            d2 = dict(d1, linear=d["linear_same_experiment"][:, 0])
            frf_rows.append(("open loop", "valve 1 -> leg 1, vs linear through the same "
                             "experiment", f"{amp:g}", _frf_agreement(d2)))
            frf_csv(f"frf_open_loop_{amp:g}.csv", d1)
        save(frf_figure(meas, "open loop: valve 1 -> leg 1, nonlinear vs linear"),
             "frf_open_loop.png")
    if frf_results:
        write("frf.json", json.dumps(frf_results))

    table = write_tables()
    if "cases" in sections:
        write("modes_home.md", "\n".join(text) + "\n")
    results["frf_agreement"] = [dict(case=r[0], response=r[1], amplitude=r[2], **r[3])
                                for r in frf_rows]
    write("analysis.json", json.dumps(results, default=_json_default, indent=1))
    wall = time.perf_counter() - t_all
    if progress is not None:
        progress("done", total, total)
    summary = table + f"\n(wall time {wall:.0f} s)\n"
    return dict(summary=summary, files=[str(f) for f in files], results=results)


def _ms(seconds) -> str:
    return "-" if not np.isfinite(seconds) else f"{1e3 * seconds:.0f}"


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, complex):
        return [x.real, x.imag]
    return str(x)


def _provenance(p: Params, cases, **config) -> dict:
    """The provenance record of analysis.json (``ups3s_jax.provenance``): the plant, and per
    case its controller, gains (values) and gains file."""
    from ..control import gains_to_dict
    from ..provenance import controller_record, provenance

    record = {}
    for case in cases:
        ctrl, gains = case.build()
        record[case.label] = dict(controller=controller_record(ctrl), gains=gains_to_dict(gains),
                                  gains_file=case.gains)
    return provenance(params=p, config=config, cases=record)
