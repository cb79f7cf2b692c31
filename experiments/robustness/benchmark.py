"""Throughput of a Monte-Carlo sweep and the nominal sensitivity tables (numbers for
docs/sweeps.md).

    python -m experiments.robustness.benchmark [--n-samples 1024] [--duration 20]
        [--controllers pid compound] [--chunk-size 64] [--sensitivity-duration 10]
        [--study] [--out out/robustness]

For every controller: one Monte-Carlo sweep of the standard distributions (prototype sensors,
seed 0) timed end to end (wall time including the compile) and in steady state (samples/s after
the first chunk, which includes the compile). Then the sensitivity d log z / d log p at the
nominal point (ideal sensors, window from 1 s). Writes benchmark.json and benchmark.md; the
machine's load average is recorded beside the timings (the numbers depend on it).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

from ups3s_jax.io import atomic_write_text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-samples", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--controllers", nargs="+", default=["pid", "compound"])
    ap.add_argument("--chunk-size", type=int, default=64)
    ap.add_argument("--sensitivity-duration", type=float, default=10.0)
    ap.add_argument("--sensitivity-controllers", nargs="*", default=None,
                    help="default: --controllers")
    ap.add_argument("--skip-sweeps", action="store_true")
    ap.add_argument("--study", action="store_true",
                    help="then run experiments.robustness.run in this process (same compiled "
                         "programs; it loads the Monte-Carlo sweeps measured here)")
    ap.add_argument("--out", default="out/robustness")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import ups3s_jax.sweeps as sw
    from ups3s_jax.sweeps.progress import ProgressBar

    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "benchmark.json"
    report = json.loads(res_path.read_text()) if res_path.exists() else {}
    report["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(),
                         "devices": [str(d) for d in jax.devices()],
                         "code_version": sw.code_version()}
    report.setdefault("sweeps", {})
    if not a.skip_sweeps:
        spec = sw.standard_monte_carlo(a.n_samples, seed=0)
        for name in a.controllers:
            load0 = os.getloadavg()
            bar = ProgressBar(f"{name:>9s}")
            t0 = time.perf_counter()
            # the folder run_study uses for the same sweep: --study then loads it
            res = sw.run_sweep(spec, name, duration=a.duration, chunk_size=a.chunk_size,
                               out_dir=out / f"mc_{name}", progress=bar)
            wall = time.perf_counter() - t0
            bar.finish()
            t = res.timing
            steady = None
            if t["chunks_computed"] > 1:
                steady = (t["samples_computed"] - min(a.chunk_size, t["samples_computed"])) / \
                    (t["loop_s"] - t["first_chunk_s"])
            s = res.summary()
            report["sweeps"][name] = {
                "n_samples": a.n_samples, "duration_s": a.duration, "chunk_size": a.chunk_size,
                "wall_s": wall, "samples_computed": t["samples_computed"],
                "chunks_loaded": t["chunks_loaded"],
                "samples_per_s_overall": t["samples_computed"] / wall if wall else None,
                "first_chunk_s_incl_compile": t["first_chunk_s"],
                "samples_per_s_steady": steady,
                "simulated_s_per_wall_s_steady": steady * a.duration if steady else None,
                "loadavg_before": load0, "loadavg_after": os.getloadavg(),
                "n_diverged": s["n_diverged"], "n_end_stop": s["n_end_stop"],
                "n_saturated": s["n_saturated"], "zc_mean": s["metrics"]["zc_mean"],
                "zc_peak": s["metrics"]["zc_peak"]}
            atomic_write_text(res_path, json.dumps(report, indent=2))
            print(json.dumps(report["sweeps"][name], indent=1))
    report.setdefault("sensitivity", {})
    for name in (a.controllers if a.sensitivity_controllers is None
                 else a.sensitivity_controllers):
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        r = sw.sensitivity(name, duration=a.sensitivity_duration, t_start=1.0)
        wall = time.perf_counter() - t0
        report["sensitivity"][name] = {**r.as_dict(), "wall_s_incl_compile": wall,
                                       "duration_s": a.sensitivity_duration,
                                       "loadavg_before": load0, "table": r.table()}
        atomic_write_text(res_path, json.dumps(report, indent=2))
        print(f"sensitivity {name}: loss {r.loss:.4e} rad, {wall:.0f} s")
        print(r.table(15))
    md = ["# Sweep benchmark", ""]
    for name, b in report["sweeps"].items():
        md.append(f"- {name}: {b['n_samples']} samples x {b['duration_s']:g} s, wall "
                  f"{b['wall_s']:.0f} s ({b['samples_per_s_overall']:.3g} samples/s overall, "
                  f"steady {b['samples_per_s_steady'] or float('nan'):.3g} samples/s), "
                  f"load {b['loadavg_before'][0]:.1f}")
    for name, r in report["sensitivity"].items():
        md += ["", f"## Sensitivity {name} ({r['duration_s']:g} s, loss {r['loss']:.4e} rad)", "",
               r["table"]]
    atomic_write_text(out / "benchmark.md", "\n".join(md) + "\n")
    print(f"wrote {res_path} and {out / 'benchmark.md'}")
    if a.study:
        from experiments.robustness.run import run_study

        t0 = time.perf_counter()
        r = run_study(out, a.duration, mc=a.n_samples, controllers=tuple(a.controllers),
                      chunk_size=a.chunk_size, sensitivity=True,
                      sensitivity_duration=a.sensitivity_duration)
        print(r["markdown"])
        print(f"study: {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
