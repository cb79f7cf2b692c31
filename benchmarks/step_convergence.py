"""Does the rollout's RK4 step resolve every sample of a Monte-Carlo sweep?

The integrator study (benchmarks/integrator_study.py) checks the step on nominal plants. This runs
the standard 256-sample Monte-Carlo sweep of the paper's 20 s motion (docs/sweeps.md) with 1, 2
and 8 RK4 substeps per control period, for the cavitation pressures 2e4 Pa (the default before
2026-12-13) and 2e5 Pa (the default since), and counts per run the samples that diverged, touched
an end stop, lost yaw (peak yaw error > 0.2 rad) or took a chamber below -10 kPa absolute, and
how many agree with 8 substeps (mean z_c within 1 %).

    python benchmarks/step_convergence.py [--out-dir /tmp/step_convergence] [--controllers pid]

Each run is an ``ups3s sweep`` into OUT_DIR/<controller>_<p_cav>_<substeps> (a rerun resumes
finished chunks); the table goes to benchmarks/results/step_convergence.md. About 25 min on the
2-core development machine for both controllers.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
RUNS = [("2e4", 1), ("2e4", 2), ("2e4", 8), ("2e5", 1), ("2e5", 2), ("2e5", 8)]


def run_sweep(out: pathlib.Path, controller: str, cavitation: str, substeps: int, n: int):
    if (out / "results.npz").exists():
        return
    cmd = [sys.executable, "-m", "ups3s", "sweep", "--standard-mc", "--n-samples", str(n),
           "--controller", controller, "--substeps", str(substeps),
           "--grid", f"cavitation_pressure={cavitation}", "--out", str(out), "--no-progress"]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def table(out_dir: pathlib.Path, controllers, n: int) -> str:
    lines = ["| controller | cavitation_pressure | substeps | diverged | end-stop contact | "
             "peak yaw error > 0.2 rad | min pressure < -10 kPa | median mean z_c (rad) | "
             "mean z_c within 1 % of 8 substeps |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for c in controllers:
        for cav, _ in sorted({(cav, 0) for cav, _ in RUNS}):
            finest = out_dir / f"{c}_{cav}_8" / "results.npz"
            ref = np.load(finest)["metric/zc_mean"] if finest.exists() else None
            for cav2, sub in RUNS:
                f = out_dir / f"{c}_{cav2}_{sub}" / "results.npz"
                if cav2 != cav or not f.exists():
                    continue
                a = np.load(f)
                zc = a["metric/zc_mean"]
                agree = ""
                if ref is not None:
                    ok = np.isfinite(zc) & np.isfinite(ref)
                    agree = f"{int(np.sum(np.abs(zc[ok] - ref[ok]) <= 0.01 * ref[ok]))}/{n}"
                lines.append(
                    f"| {c} | {cav} Pa | {sub} | {int(a['metric/diverged'].sum())} | "
                    f"{int(a['metric/end_stop'].sum())} | "
                    f"{int((a['metric/yaw_error_peak'] > 0.2).sum())} | "
                    f"{int((a['metric/min_pressure'] < -1e4).sum())} | "
                    f"{np.nanmedian(zc):.4g} | {agree} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="/tmp/step_convergence")
    ap.add_argument("--controllers", default="pid,compound")
    ap.add_argument("--n-samples", type=int, default=256)
    ap.add_argument("--table-only", action="store_true", help="only tabulate finished runs")
    ap.add_argument("--out", default=str(HERE / "results" / "step_convergence.md"))
    a = ap.parse_args(argv)
    out_dir = pathlib.Path(a.out_dir)
    controllers = a.controllers.split(",")
    if not a.table_only:
        for c in controllers:
            for cav, sub in RUNS:
                run_sweep(out_dir / f"{c}_{cav}_{sub}", c, cav, sub, a.n_samples)
    text = ("# RK4 step against the standard Monte-Carlo sweep (256 samples, paper motion 20 s, "
            "hand-set gains, prototype sensors, seed 0)\n\n" + table(out_dir, controllers,
                                                                    a.n_samples))
    pathlib.Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
