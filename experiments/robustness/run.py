"""The standard robustness study: the paper's motion on a grid of effective bulk modulus
(2e8 .. 1.4e9 Pa) x payload scale (0.5x .. 2x the 200 kg platform mass), for PID and compound
impedance control with hand-set gains, plus tuned gains for every gains JSON given; optionally a
Monte-Carlo study over the standard distributions (docs/sweeps.md) on the same samples for every
controller, and the local sensitivity table.

    python -m experiments.robustness.run [--duration 20] [--n-bulk 7] [--n-payload 7]
        [--mc 0] [--gains tuned_compound.json ...] [--sensitivity] [--out out/robustness]

Every sweep is resumable (rerun the same command after an interruption). Writes per controller
grid_<label>/ and mc_<label>/ sweep folders, heatmaps, failure maps, distribution and comparison
figures, and robustness.md / robustness.json with the numbers.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from ups3s_jax.io import atomic_write_text


def _label(name, tuned_from=None, taken=()):
    """Label of a run: the controller name, or for a gains JSON written by ``ups3s tune``
    "<name>_nominal_tuned" / "<name>_robust_tuned" (from its "tuning" record), made unique."""
    if tuned_from is None:
        return name
    info = json.loads(pathlib.Path(tuned_from).read_text()).get("tuning", {})
    kind = "robust" if info.get("plant_samples", 0) else "nominal" if info else "given"
    label, i = f"{name}_{kind}_tuned", 2
    while label in taken:
        label, i = f"{name}_{kind}_tuned{i}", i + 1
    return label


def _row(label, res, window):
    s = res.summary()
    m = s["metrics"]
    zc = m["zc_mean"]
    return {"controller": label, "n": s["n_samples"], "n_diverged": s["n_diverged"],
            "n_end_stop": s["n_end_stop"], "n_saturated": s["n_saturated"],
            "zc_mean_mean": zc.get("mean"), "zc_mean_p95": zc.get("p95"),
            "zc_mean_max": zc.get("max"), "zc_peak_max": m["zc_peak"].get("max"),
            "yaw_error_peak_max": m["yaw_error_peak"].get("max"),
            "peak_leg_force_max": m["peak_leg_force"].get("max"),
            "window_start_s": window, "wall_s": res.timing.get("wall_s"),
            "samples_per_s": res.timing.get("samples_per_s")}


def _table(rows, title):
    def f(v):
        return "--" if v is None else f"{v:.3g}"
    lines = [f"### {title}", "",
             "| controller | samples | diverged | end stop | saturated | mean z_c: mean | p95 | "
             "max | max peak z_c | max peak yaw err | max leg force (N) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['n']} | {r['n_diverged']} | {r['n_end_stop']} | "
                     f"{r['n_saturated']} | {f(r['zc_mean_mean'])} | {f(r['zc_mean_p95'])} | "
                     f"{f(r['zc_mean_max'])} | {f(r['zc_peak_max'])} | "
                     f"{f(r['yaw_error_peak_max'])} | {f(r['peak_leg_force_max'])} |")
    return "\n".join(lines)


def run_study(out_dir="out/robustness", duration=20.0, n_bulk=7, n_payload=7, mc=0,
              controllers=("pid", "compound"), gains_files=(), t_start=1.0, chunk_size=64,
              sensitivity=False, sensitivity_duration=10.0, progress=True, seed=0) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import ups3s_jax.sweeps as sw
    from ups3s_jax.control import get_controller, load_gains, read_gains_file
    from ups3s_jax.plotting import save_figure
    from ups3s_jax.sweeps import plots
    from ups3s_jax.sweeps.progress import ProgressBar

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(name, name, None) for name in controllers]
    for path in gains_files or ():
        named = read_gains_file(path).controller
        if named is None:
            raise ValueError(f"gains file {path}: does not name its controller")
        runs.append((_label(named, path, [r[0] for r in runs]), named,
                     load_gains(path, get_controller(named))))

    def sweep(spec, folder, name, gains, label):
        bar = ProgressBar(f"{label:>14s}") if progress else None
        res = sw.run_sweep(spec, name, gains, duration=duration, t_start=t_start,
                           chunk_size=chunk_size, out_dir=out / folder, progress=bar)
        if bar:
            bar.finish()
        return res

    files, md, report = [], [f"# Robustness study ({duration:g} s paper motion, metric window "
                                 f"from {t_start:g} s)", ""], {}
    grid_spec = sw.standard_grid_spec(n_bulk, n_payload, seed=seed)
    grid = {}
    for label, name, gains in runs:
        grid[label] = sweep(grid_spec, f"grid_{label}", name, gains, label)
        files.append(save_figure(plots.plot_heatmap(
            grid[label], title=f"{label}: mean z_c from {t_start:g} s"),
            out / f"heatmap_{label}.png", 120))
        files.append(save_figure(plots.plot_failure_map(grid[label]),
                                 out / f"failure_map_{label}.png", 120))
    rows = [_row(k, v, t_start) for k, v in grid.items()]
    report["grid"] = {"rows": rows, "mean_zc_grid": {k: v.grid_stat("zc_mean").tolist()
                                                     for k, v in grid.items()},
                      "bulk_modulus": grid[runs[0][0]].grid_values("bulk_modulus").tolist(),
                      "platform_mass": grid[runs[0][0]].grid_values("platform_mass").tolist()}
    md += [_table(rows, f"Grid: bulk modulus 2e8..1.4e9 Pa ({n_bulk}) x payload 0.5..2x "
                        f"({n_payload}), prototype sensors"), ""]
    files.append(save_figure(plots.plot_distribution(grid, title="mean z_c over the grid cells"),
                             out / "grid_zc_distribution.png", 120))
    if mc:
        mc_spec = sw.standard_monte_carlo(mc, seed=seed)
        mcs = {}
        for label, name, gains in runs:
            mcs[label] = sweep(mc_spec, f"mc_{label}", name, gains, label)
            files.append(save_figure(plots.plot_failure_map(mcs[label], "bulk_modulus",
                                                            "platform_mass"),
                                     out / f"mc_failure_map_{label}.png", 120))
        rows = [_row(k, v, t_start) for k, v in mcs.items()]
        report["monte_carlo"] = {"rows": rows, "n_samples": mc, "seed": seed}
        md += [_table(rows, f"Monte Carlo: {mc} samples of the standard distributions, "
                            f"seed {seed} (same samples for every controller)"), ""]
        files.append(save_figure(plots.plot_distribution(mcs), out / "mc_zc_distribution.png",
                                 120))
        files.append(save_figure(plots.plot_comparison(
            mcs, title=f"robustness, {mc} Monte-Carlo samples"), out / "mc_comparison.png", 120))
    else:
        files.append(save_figure(plots.plot_comparison(grid, title="robustness over the grid"),
                                 out / "grid_comparison.png", 120))
    if sensitivity:
        report["sensitivity"] = {}
        for label, name, gains in runs:
            t0 = time.perf_counter()
            res = sw.sensitivity(name, gains, duration=sensitivity_duration, t_start=t_start)
            report["sensitivity"][label] = {**res.as_dict(), "wall_s": time.perf_counter() - t0}
            md += [f"### Sensitivity, {label} ({sensitivity_duration:g} s, ideal sensors, "
                   f"loss = mean smooth z_c from {t_start:g} s = {res.loss:.4e} rad)", "",
                   res.table(), ""]
    atomic_write_text(out / "robustness.md", "\n".join(md))
    atomic_write_text(out / "robustness.json", json.dumps(report, indent=2))
    files += [out / "robustness.md", out / "robustness.json"]
    return {"report": report, "markdown": "\n".join(md), "files": files}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="s of paper motion (20)")
    ap.add_argument("--n-bulk", type=int, default=7)
    ap.add_argument("--n-payload", type=int, default=7)
    ap.add_argument("--mc", type=int, default=0, help="Monte-Carlo samples (0: grid only)")
    ap.add_argument("--controllers", nargs="+", default=["pid", "compound"])
    ap.add_argument("--gains", action="append", default=[], help="tuned gains JSON (repeatable)")
    ap.add_argument("--t-start", type=float, default=1.0)
    ap.add_argument("--chunk-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensitivity", action="store_true", help="also the sensitivity tables")
    ap.add_argument("--sensitivity-duration", type=float, default=10.0)
    ap.add_argument("--out", default="out/robustness")
    a = ap.parse_args(argv)
    r = run_study(a.out, a.duration, a.n_bulk, a.n_payload, a.mc, tuple(a.controllers), a.gains,
                  a.t_start, a.chunk_size, a.sensitivity, a.sensitivity_duration, seed=a.seed)
    print(r["markdown"])
    for f in r["files"]:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
