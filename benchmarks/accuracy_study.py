"""Does the default rollout resolve every plant the sweeps and the tuner visit? (issue 14 item 4)

Part 1, sweeps: Monte-Carlo sweeps (hand-set compound, hand-set PID, and the nominal-tuned
compound gains of ``benchmarks/results/tuning_nominal_vs_robust_compound_gains.json``) on the
standard distributions (``sweeps.standard``) and on wider ones (bulk modulus log-uniform down to
1e8 Pa, payload log-uniform up to 3x), each run three times on the same plants and noise:
  * plain     the default RolloutConfig (RK4Embedded, 2 substeps, the diagnostic flags),
  * refined   the same with the in-scan refinement of flagged ticks at 16 substeps,
  * fine      16x finer fixed step (32 substeps, no refinement): the reference.
The sweeps' own rerun pass is off (refine_substeps=0 in run_sweep). Per run it counts the
samples flagged (``resolved`` False), the unflagged ones off by more than 1 % in mean z_c against
the fine step ("wrong"), and the largest relative error among unflagged samples.

Part 2, stiff reference: open loop (the zero-mean valve sine of ``validation``) and closed loop
(PID, paper motion, ideal sensors) against scipy Radau at rtol 1e-9, at E' = 1e8, 2e8, 7e8 and
1.4e9 Pa: max attitude and pressure deviation of the default rollout and of the plain RK4 path.

    python benchmarks/accuracy_study.py [--n-samples 256] [--duration 10] [--radau-duration 2]
        [--out-dir /tmp/accuracy_study] [--parts sweeps,radau] [--table-only]

Sweep folders under OUT_DIR resume (a rerun recomputes nothing finished). Tables go to
benchmarks/results/accuracy_sweeps.md and accuracy_radau.md.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time
import warnings

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
TUNED = HERE / "results" / "tuning_nominal_vs_robust_compound_gains.json"
GAINS = ("compound hand-set", "pid hand-set", "compound tuned")
DISTRIBUTIONS = ("standard", "wider")


def configs():
    from ups3s_jax.rollout import RolloutConfig
    return {"plain": RolloutConfig(),                       # the default: flag, no refinement
            "refined": RolloutConfig(refine_substeps=16),  # refine flagged ticks in the scan
            "fine": RolloutConfig(substeps=32, refine_substeps=0),
            "tight": RolloutConfig(refine_substeps=16, error_tolerance=1e-4)}


def spec_for(dist: str, n: int, seed: int = 0):
    from ups3s_jax.sweeps.spec import SweepSpec, log_uniform
    from ups3s_jax.sweeps.standard import standard_distributions
    d = dict(standard_distributions())
    if dist == "wider":
        d["bulk_modulus"] = log_uniform(1e8, 1.4e9)
        d["platform_mass"] = log_uniform(0.5, 3.0, relative=True)
    return SweepSpec(distributions=d, n_samples=n, seed=seed)


def controller_and_gains(name: str):
    if name == "compound tuned":
        data = json.loads(TUNED.read_text())
        return "compound", data.get("candidates", data)["nominal-tuned"]
    return name.split()[0], None


def run_sweeps(out_dir: pathlib.Path, n: int, duration: float, which=("fine", "plain", "refined")):
    from ups3s_jax.sweeps import run_sweep
    cfgs = configs()
    for label in which:
        for dist in DISTRIBUTIONS:
            for gname in GAINS:
                folder = out_dir / f"{gname.replace(' ', '_')}_{dist}_{label}"
                if (folder / "results.npz").exists():
                    continue
                controller, gains = controller_and_gains(gname)
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    run_sweep(spec_for(dist, n), controller, gains, duration=duration,
                              config=cfgs[label], out_dir=folder, refine_substeps=0)
                print(f"{folder.name}: {time.perf_counter() - t0:.0f} s", flush=True)


def sweep_table(out_dir: pathlib.Path, n: int, duration: float) -> str:
    rows = [f"# Default step against 16x finer, {n}-sample Monte-Carlo sweeps, paper motion "
            f"{duration:g} s (benchmarks/accuracy_study.py)", "",
            "Per run: flagged (resolved False) / wrong = unflagged and off by > 1 % in mean z_c "
            "from the fine run / largest relative error among the unflagged; refined: samples "
            "(ticks) refined inside the scan. plain: the default RolloutConfig() (no refinement), "
            "judged at 1e-3 and (re-thresholding its local_error metric) at 1e-4; refined: "
            "tolerance 1e-3 with refinement at 16 substeps; tight: tolerance 1e-4 with "
            "refinement; fine: 32 substeps.", "",
            "| gains | distribution | refined: flagged / wrong / max err | refined | "
            "tight: flagged / wrong / max err | refined | plain @1e-3 | plain @1e-4 | "
            "fine: flagged |", "|---|---|---|---:|---|---:|---|---|---:|"]
    for dist in DISTRIBUTIONS:
        for gname in GAINS:
            base = out_dir / f"{gname.replace(' ', '_')}_{dist}"
            res = {}
            for label in ("refined", "tight", "plain", "fine"):
                f = pathlib.Path(f"{base}_{label}") / "results.npz"
                if f.exists():
                    res[label] = np.load(f)
            if "fine" not in res:
                continue
            ref = res["fine"]["metric/zc_mean"]

            def stats(a, tol=None):
                zc = a["metric/zc_mean"]
                if tol is None:
                    flagged = ~a["metric/resolved"].astype(bool)
                else:
                    le = np.nan_to_num(a["metric/local_error"], nan=np.inf)
                    flagged = (le > tol) | a["metric/diverged"].astype(bool)
                rel = np.abs(zc - ref) / np.abs(ref)
                rel = np.where(np.isfinite(rel), rel, np.inf)
                unfl = ~flagged
                wrong = int(np.sum(unfl & (rel > 0.01)))
                worst = float(np.max(rel[unfl])) if unfl.any() else float("nan")
                return f"{int(flagged.sum())} / {wrong} / {worst:.1e}"

            def refined(a):
                rt = a["metric/refined_ticks"]
                return f"{int(np.sum(rt > 0))} ({int(np.sum(rt))})"

            cells = [gname, dist]
            for label in ("refined", "tight"):
                cells += ([stats(res[label]), refined(res[label])] if label in res
                          else ["-", "-"])
            cells += ([stats(res["plain"]), stats(res["plain"], 1e-4)] if "plain" in res
                      else ["-", "-"])
            cells.append(str(int(np.sum(~res["fine"]["metric/resolved"].astype(bool)))))
            rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def radau_table(duration: float, moduli=(1e8, 2e8, 7e8, 1.4e9)) -> str:
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller
    from ups3s_jax.plant import initial_state
    from ups3s_jax.references import paper_motion
    from ups3s_jax.rollout import RolloutConfig, reference_samples, run_closed_loop
    from ups3s_jax.sensors import SensorConfig
    from ups3s_jax.simulation import control_times
    from ups3s_jax.validation import (closed_loop_radau, open_loop_fixed_step, open_loop_radau,
                                      open_loop_test_input)

    n = int(round(duration / 1e-3))
    cfgs = configs()
    lines = [f"# Against scipy Radau (rtol 1e-9), {duration:g} s (benchmarks/accuracy_study.py)",
             "", "| loop | E' (Pa) | config | max attitude dev (rad) | max pressure dev (Pa) | "
             "resolved | refined ticks | Radau wall (s) |", "|---|---|---|---:|---:|---|---:|---:|"]
    pid = get_controller("pid")
    for modulus in moduli:
        p = ups.default_params().replace(bulk_modulus=jnp.asarray(modulus))
        # open loop
        state0 = initial_state(ups.home_attitude(p), p)
        u = open_loop_test_input(jnp.arange(n) * 1e-3, state0.spool_position, amplitude=0.2)
        t0 = time.perf_counter()
        stiff = open_loop_radau(p, state0, u)
        t_radau = time.perf_counter() - t0
        for label in ("plain", "refined"):
            fixed, err = jax.jit(open_loop_fixed_step, static_argnames=("rollout",))(
                p, state0, u, rollout=cfgs[label])
            dq = float(jnp.max(jnp.abs(fixed.q - stiff.q)))
            dp = float(max(jnp.max(jnp.abs(fixed.pressure_a - stiff.pressure_a)),
                           jnp.max(jnp.abs(fixed.pressure_b - stiff.pressure_b))))
            emax = float(jnp.max(err))
            lines.append(f"| open | {modulus:.1e} | {label} | {dq:.2e} | {dp:.2e} | "
                         f"{emax <= 1e-3} ({emax:.1e}) | - | {t_radau:.0f} |")
        # closed loop, PID, ideal sensors
        ref = paper_motion(control_times(duration, 1e-3))
        refs = reference_samples(ref, p)
        state0 = initial_state(ref.q[0], p)
        t0 = time.perf_counter()
        states, _ = closed_loop_radau(p, pid, pid.default_gains(), refs, state0)
        t_radau = time.perf_counter() - t0
        for label in ("plain", "refined"):
            tr = jax.jit(run_closed_loop, static_argnames=("controller", "config"))(
                p, pid, pid.default_gains(), refs, state0, jax.random.PRNGKey(0),
                SensorConfig.ideal(), cfgs[label])
            dq = float(np.max(np.abs(np.asarray(tr.q) - states.q)))
            dp = float(max(np.max(np.abs(np.asarray(tr.pressure_a) - states.pressure_a)),
                           np.max(np.abs(np.asarray(tr.pressure_b) - states.pressure_b))))
            lines.append(f"| closed (PID) | {modulus:.1e} | {label} | {dq:.2e} | {dp:.2e} | "
                         f"{bool(tr.resolved)} ({float(jnp.nanmax(tr.local_error)):.1e}) | "
                         f"{int(tr.refined_ticks)} | {t_radau:.0f} |")
        print("\n".join(lines[-4:]), flush=True)
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="/tmp/accuracy_study")
    ap.add_argument("--n-samples", type=int, default=256)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--radau-duration", type=float, default=2.0)
    ap.add_argument("--parts", default="sweeps,radau")
    ap.add_argument("--configs", default="fine,plain,refined")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out_dir)
    parts = a.parts.split(",")
    if "sweeps" in parts:
        if not a.table_only:
            run_sweeps(out, a.n_samples, a.duration, tuple(a.configs.split(",")))
        text = sweep_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_sweeps.md").write_text(text)
        print(text, flush=True)
    if "radau" in parts and not a.table_only:
        text = radau_table(a.radau_duration)
        (HERE / "results" / "accuracy_radau.md").write_text(text)
        print(text, flush=True)


if __name__ == "__main__":
    main()
