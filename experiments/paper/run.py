"""The paper's experiment (Section 5) in simulation: PID, joint-only and compound impedance
control on the roll/pitch test motion, Figs. 10-14 as PNG and the table of mean and peak z_c
(Markdown and JSON) beside the paper's measured values (Fig. 13).

    python -m experiments.paper.run [--duration 20] [--out out/paper] [--gains FILE ...]
    ups3s paper                      (the same)

z_c statistics are given for the whole run and for the window from 1 s on: the plant starts at
rest while the reference starts at full speed (model.md 8).
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from ups3s_jax.io import atomic_write_text
from ups3s_jax.plotting import save_figures

# Fig. 13 of the paper, read off the text (Section 5): rad
PAPER_MEASURED = {
    "pid": {"zc_mean": 0.01, "zc_peak": 0.02},
    "compound": {"zc_mean": 0.005, "zc_peak": 0.01},
}
CONTROLLER_LABELS = {"pid": "PID", "joint": "joint-only impedance",
                     "compound": "compound impedance",
                     "compound_ff": "compound + feedforward (65 gains)"}


def _row(name, traj, t_start):
    from ups3s_jax.metrics import error_summary

    whole = error_summary(traj, t_start=0.0)
    after = error_summary(traj, t_start=t_start)
    force = np.asarray(traj.actuator_force)
    u = np.asarray(traj.valve_input)
    return {
        "controller": name,
        "diverged": bool(traj.diverged),
        "zc_mean_whole": float(whole.zc_mean), "zc_peak_whole": float(whole.zc_peak),
        "zc_mean": float(after.zc_mean), "zc_peak": float(after.zc_peak),
        "zc_rms": float(after.zc_rms),
        "yaw_error_peak": float(after.err_peak[2]), "yaw_error_rms": float(after.err_rms[2]),
        "peak_leg_force": float(np.max(np.abs(force))),
        "valve_saturation_fraction": float(np.mean(np.abs(u) >= 1.0)),
        "paper_zc_mean": PAPER_MEASURED.get(name, {}).get("zc_mean"),
        "paper_zc_peak": PAPER_MEASURED.get(name, {}).get("zc_peak"),
    }


def _markdown(rows, duration, t_start):
    fmt = lambda v: "-" if v is None else f"{v:.2e}"  # noqa: E731
    lines = [f"Paper motion, {duration:g} s, nominal plant, prototype sensors. z_c in rad; "
             f"'from {t_start:g} s' excludes the start transient.", "",
             "| controller | mean z_c (from 1 s) | peak z_c (from 1 s) | mean z_c (whole) | "
             "peak z_c (whole) | paper mean | paper peak | yaw peak (rad) | peak leg force (N) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {CONTROLLER_LABELS.get(r['controller'], r['controller'])}"
                     f"{' (DIVERGED)' if r['diverged'] else ''} | {fmt(r['zc_mean'])} | "
                     f"{fmt(r['zc_peak'])} | {fmt(r['zc_mean_whole'])} | "
                     f"{fmt(r['zc_peak_whole'])} | {fmt(r['paper_zc_mean'])} | "
                     f"{fmt(r['paper_zc_peak'])} | {fmt(r['yaw_error_peak'])} | "
                     f"{r['peak_leg_force']:.0f} |")
    return "\n".join(lines) + "\n"


def paper_figures(trajs: dict, t_start: float = 1.0) -> dict:
    """The paper's Figs. 10-14 from {controller name: trajectory}: {file stem: Figure} (save
    them with ``ups3s_jax.plotting.save_figures``)."""
    from ups3s_jax.metrics import binned_error_vs_speed, command_speed, comprehensive_error
    from ups3s_jax.plotting import subplots

    figures = {}
    styles = {"pid": ("tab:red", "PID"), "joint": ("tab:green", "joint-only impedance"),
              "compound": ("tab:blue", "compound impedance"),
              "compound_ff": ("tab:purple", CONTROLLER_LABELS["compound_ff"])}
    any_traj = next(iter(trajs.values()))
    t = np.asarray(any_traj.t)
    q_ref = np.asarray(any_traj.q_ref)

    def save(fig, name):
        fig.tight_layout()
        figures[name] = fig

    for fig_no, axis, label in ((10, 0, "roll"), (11, 1, "pitch")):
        fig, ax = subplots(figsize=(8, 4))
        ax.plot(t, q_ref[:, axis], "k--", lw=1, label="command")
        for name in ("pid", "compound"):
            if name in trajs:
                ax.plot(t, np.asarray(trajs[name].q)[:, axis], color=styles[name][0], lw=1.1,
                        label=styles[name][1])
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{label} (rad)")
        ax.set_title(f"Fig. {fig_no}: {label} tracking")
        ax.legend()
        ax.grid(alpha=0.3)
        save(fig, f"fig{fig_no}_{label}_tracking")

    fig, ax = subplots(figsize=(6, 6))
    ax.plot(q_ref[:, 1], q_ref[:, 0], "k--", lw=1, label="command")
    for name in ("pid", "compound"):
        if name in trajs:
            q = np.asarray(trajs[name].q)
            ax.plot(q[:, 1], q[:, 0], color=styles[name][0], lw=1, label=styles[name][1])
    ax.set_xlabel("pitch (rad)")
    ax.set_ylabel("roll (rad)")
    ax.set_title("Fig. 12: pitch-roll plane")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "fig12_pitch_roll_plane")

    fig, ax = subplots(figsize=(8, 4))
    for name, traj in trajs.items():
        ax.plot(t, np.asarray(comprehensive_error(traj)), color=styles[name][0], lw=1,
                label=styles[name][1])
    ax.axvline(t_start, color="grey", ls=":", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("z_c (rad)")
    ax.set_title("Fig. 13: comprehensive error")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "fig13_comprehensive_error")

    fig, ax = subplots(figsize=(8, 4))
    for name, traj in trajs.items():
        keep = np.asarray(traj.t) >= t_start
        ax.scatter(np.asarray(command_speed(traj))[keep], np.asarray(comprehensive_error(traj))[keep],
                   s=1, alpha=0.2, color=styles[name][0])
        b = binned_error_vs_speed(traj, n_bins=12, t_start=t_start)
        ax.plot(np.asarray(b.centers), np.asarray(b.zc_mean), "o-", color=styles[name][0],
                label=f"{styles[name][1]} (bin mean)")
    ax.set_xlabel("command speed v_c (rad/s)")
    ax.set_ylabel("z_c (rad)")
    ax.set_title(f"Fig. 14: z_c against command speed (t >= {t_start:g} s)")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "fig14_error_vs_speed")
    return figures


def paper_gains(gains_files=(), controllers=("pid", "joint", "compound")) -> tuple:
    """(controllers, {controller: gains}) of ``run_paper``: each gains file replaces the
    hand-set gains of the controller it names (a tuned family beyond the paper's is added);
    ``ValueError`` naming the file for anything wrong, before any rollout."""
    from ups3s_jax.control import get_controller, load_gains, read_gains_file

    overrides = {}
    controllers = tuple(controllers)
    for path in gains_files or ():
        named = read_gains_file(path).controller
        if named in CONTROLLER_LABELS and named not in controllers:
            controllers += (named,)     # a tuned family beyond the paper's (e.g. compound_ff)
        if named not in controllers:
            raise ValueError(f"gains file {path}: names controller {named!r}; expected one of "
                             f"{list(controllers)}")
        overrides[named] = load_gains(path, get_controller(named))
    return controllers, overrides


def run_paper(out_dir="out/paper", duration: float = 20.0, controllers=("pid", "joint", "compound"),
              gains_files=(), t_start: float = 1.0, progress=print,
              progress_bar: bool = False) -> dict:
    """Run the three controllers on the nominal plant; write figures and the table.

    Args:
      gains_files: gains JSON files (``ups3s tune`` output); each replaces the hand-set gains of
        the controller it names.
    Returns: {"rows": [...], "files": [...]}.
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    import ups3s_jax as ups
    from ups3s_jax.control import gains_to_dict, get_controller, strict_json
    from ups3s_jax.provenance import controller_record, provenance

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    controllers, overrides = paper_gains(gains_files, controllers)
    p = ups.default_params()
    trajs, rows = {}, []
    from ups3s_jax.progress import ProgressBar

    bar = ProgressBar("paper", enabled=progress_bar)
    ticks = int(round(duration / ups.RolloutConfig().dt))
    total = ticks * len(controllers)
    for i, name in enumerate(controllers):
        def show(done, _ticks, i=i, name=name):
            bar.update(i * ticks + done, total, "ticks", extra=f"running {name}")

        show(0, ticks)
        t0 = time.perf_counter()
        traj = ups.simulate(p, name, gains=overrides.get(name), duration=duration,
                            progress=show if progress_bar else None)
        traj.q.block_until_ready()
        trajs[name] = traj
        rows.append(_row(name, traj, t_start))
        rows[-1]["gains"] = "tuned (" + str(gains_files) + ")" if name in overrides else "hand-set"
        bar.finish()
        progress(f"  {CONTROLLER_LABELS[name]}: {time.perf_counter() - t0:.1f} s "
                 f"(mean z_c from {t_start:g} s = {rows[-1]['zc_mean']:.2e} rad)")
    files = save_figures(paper_figures(trajs, t_start), out, bbox_inches=None)
    table = _markdown(rows, duration, t_start)
    atomic_write_text(out / "table.md", table)
    record = provenance(params=p, seed=0, config=ups.RolloutConfig(),
                        controllers={name: controller_record(get_controller(name))
                                     for name in controllers},
                        gains_used={name: gains_to_dict(overrides[name]) if name in overrides else
                               gains_to_dict(get_controller(name).default_gains())
                               for name in controllers},
                        gains_files=[str(g) for g in gains_files or ()])
    atomic_write_text(out / "table.json", strict_json({
        "duration_s": duration, "window_start_s": t_start, "rows": rows,
        "provenance": record}))
    files += [out / "table.md", out / "table.json"]
    return {"rows": rows, "files": files, "table": table}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--out", default="out/paper")
    ap.add_argument("--gains", action="append", default=[], help="tuned gains JSON (repeatable)")
    a = ap.parse_args(argv)
    result = run_paper(a.out, a.duration, gains_files=a.gains)
    print(result["table"])
    for path in result["files"]:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
