"""Does the default rollout resolve every plant the sweeps and the tuner visit? (issue 14 item 4)

Part 1, sweeps: Monte-Carlo sweeps (hand-set compound, hand-set PID, and the nominal-tuned
compound gains of ``benchmarks/results/tuning_nominal_vs_robust_compound_gains.json``) on the
standard distributions (``sweeps.standard``) and on wider ones (bulk modulus log-uniform down to
1e8 Pa, payload log-uniform up to 3x), each run in several configs on the same plants and noise
(``configs()``; ``--configs``):
  * plain     the default RolloutConfig (RK4Embedded, 2 substeps, the diagnostic flags),
  * etd       ETDRK4 at one step per tick,
  * refined / tight   in-scan refinement of flagged ticks at 16 substeps, tolerance 1e-3 / 1e-4,
  * fine      16x finer fixed step (32 RK4 substeps, no refinement): the reference.
The sweeps' own rerun pass is off (refine_substeps=0 in run_sweep). Per run it counts the
samples flagged (``resolved`` False), the unflagged ones off by more than 1 % in mean z_c against
the fine step ("wrong"), and the largest relative error among unflagged samples, over the
samples both runs hold (a partial sweep's finished chunks count). A sweep runs with the
prototype's sensors (``sensors.SensorConfig()``: x1 quantised to 9e-5 m) or, with the suffix
``:unquantised`` in ``--sweeps``, the same sensors without the quantiser (same noise): the
quantiser makes the closed loop a discontinuous map of its state, so there the comparison
judges the integrator alone.

Part 1b, conditioning (``--parts conditioning``): every sample of the prototype-sensor sweeps
that the default gets wrong by more than 1 % without flagging it (and a few it gets right, as
controls) is run again on its own: the reference with the start perturbed by 1e-7, 1e-6 and 1e-5 rad in yaw (far below
the sensors' resolution: the inclinometer noise is 5.6e-4 rad), and default and reference
without the quantiser. A sample whose reference moves by more than 1 % under such a
perturbation has no mean z_c to 1 % for any step to match: its value is decided by which side
of a quantisation step some reading falls. Table: benchmarks/results/accuracy_conditioning.md.

Part 2, stiff reference: open loop (the zero-mean valve sine of ``validation``) and closed loop
(PID, paper motion, ideal sensors) against scipy Radau at rtol 1e-9, at E' = 1e8, 2e8, 7e8 and
1.4e9 Pa: max attitude and pressure deviation of the configs ``--radau-configs``. The Radau
runs are cached in OUT_DIR; ``--table-only`` tabulates the cached ones.

    python benchmarks/accuracy_study.py [--n-samples 256] [--duration 10] [--radau-duration 2]
        [--out-dir /tmp/accuracy_study] [--parts sweeps,conditioning,radau]
        [--configs fine,plain,etd] [--sweeps compound_tuned:standard[:unquantised],...]
        [--radau-configs plain,etd,fine] [--table-only]

Sweep folders under OUT_DIR resume (a rerun recomputes nothing finished, chunk by chunk). Tables
go to benchmarks/results/accuracy_sweeps.md, accuracy_conditioning.md and accuracy_radau.md.
"""

from __future__ import annotations

import argparse
import functools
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
SENSORS = ("prototype", "unquantised")
# start perturbations of the conditioning check, rad in yaw
PERTURBATIONS = (1e-7, 1e-6, 1e-5)


def configs():
    from ups3s_jax.integrate import ETDRK4, RK4, RK4Embedded
    from ups3s_jax.rollout import RolloutConfig
    return {"plain": RolloutConfig(),                       # the default: flag, no refinement
            "refined": RolloutConfig(refine_substeps=16),  # refine flagged ticks in the scan
            # the reference: RK4 (with its estimate) at 32 substeps, whatever the default solver
            "fine": RolloutConfig(substeps=32, solver=RK4Embedded(), refine_substeps=0),
            "tight": RolloutConfig(refine_substeps=16, error_tolerance=1e-4),
            "rk4": RolloutConfig(solver=RK4()),             # the former path, no estimate
            # exponential RK4 with the per-chamber pressure diagonal, one step per tick
            "etd": RolloutConfig(solver=ETDRK4(), substeps=1),
            }


def spec_for(dist: str, n: int, seed: int = 0):
    from ups3s_jax.sweeps.spec import SweepSpec, log_uniform
    from ups3s_jax.sweeps.standard import standard_distributions
    d = dict(standard_distributions())
    if dist == "wider":
        d["bulk_modulus"] = log_uniform(1e8, 1.4e9)
        d["platform_mass"] = log_uniform(0.5, 3.0, relative=True)
    return SweepSpec(distributions=d, n_samples=n, seed=seed)


def sensors_for(variant: str):
    """The sweep's nominal sensors: the prototype's, or the same without the quantiser."""
    from ups3s_jax.sensors import SensorConfig
    return SensorConfig() if variant == "prototype" else SensorConfig(displacement_resolution=0.0)


def folder_name(gname: str, dist: str, sensors: str, label: str) -> str:
    tail = "" if sensors == "prototype" else f"_{sensors}"
    return f"{gname.replace(' ', '_')}_{dist}{tail}_{label}"


def controller_and_gains(name: str):
    if name == "compound tuned":
        data = json.loads(TUNED.read_text())
        return "compound", data.get("candidates", data)["nominal-tuned"]
    return name.split()[0], None


def sweep_order(text: str | None):
    """[(gains, distribution, sensors)] from "compound_tuned:wider,pid_hand-set:standard:
    unquantised,..." (None: all with the prototype's sensors, distribution-major)."""
    if not text:
        return [(g, d, "prototype") for d in DISTRIBUTIONS for g in GAINS]
    out = []
    for item in text.split(","):
        g, d, *rest = item.split(":")
        g = g.replace("_", " ")
        sens = rest[0] if rest else "prototype"
        if g not in GAINS or d not in DISTRIBUTIONS or sens not in SENSORS or len(rest) > 1:
            raise ValueError(f"--sweeps item {item!r}: gains must be one of {GAINS} (spaces as "
                             f"_), distribution one of {DISTRIBUTIONS}, sensors (optional) one "
                             f"of {SENSORS}")
        out.append((g, d, sens))
    return out


def run_sweeps(out_dir: pathlib.Path, n: int, duration: float, which=("fine", "plain", "refined"),
               order=None):
    from ups3s_jax.sweeps import run_sweep
    cfgs = configs()
    for label in which:
        for gname, dist, sens in (order or sweep_order(None)):
            folder = out_dir / folder_name(gname, dist, sens, label)
            if (folder / "results.npz").exists():
                continue
            controller, gains = controller_and_gains(gname)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                run_sweep(spec_for(dist, n), controller, gains, duration=duration,
                          config=cfgs[label], out_dir=folder, refine_substeps=0,
                          sensors=sensors_for(sens))
            print(f"{folder.name}: {time.perf_counter() - t0:.0f} s", flush=True)


def load_samples(folder: pathlib.Path):
    """The samples a sweep folder holds so far (a finished or a partial sweep: its chunk files),
    as {field: array} sorted by sample index; None if there are none."""
    files = sorted((folder / "chunks").glob("chunk_*.npz")) if (folder / "chunks").exists() else []
    if not files:
        return None
    parts = [np.load(f) for f in files]
    keys = ["sample_index"] + [k for k in parts[0].files if k.startswith("metric/")]
    data = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    order = np.argsort(data["sample_index"])
    return {k: v[order] for k, v in data.items()}


def _common(a, b):
    """a, b restricted to the sample indices both hold."""
    idx = np.intersect1d(a["sample_index"], b["sample_index"])
    pick = lambda d: {k: v[np.searchsorted(d["sample_index"], idx)] for k, v in d.items()}  # noqa
    return pick(a), pick(b)


def _rel_error(a, fine):
    """|mean z_c - reference| / reference of the samples both hold (inf where not finite)."""
    a, r = _common(a, fine)
    ref = r["metric/zc_mean"]
    rel = np.abs(a["metric/zc_mean"] - ref) / np.abs(ref)
    return a, np.where(np.isfinite(rel), rel, np.inf)


def _flagged(a, tol=None):
    if tol is None:
        return ~a["metric/resolved"].astype(bool)
    le = np.nan_to_num(a["metric/local_error"], nan=np.inf)
    return (le > tol) | a["metric/diverged"].astype(bool)


def sweep_table(out_dir: pathlib.Path, n: int, duration: float) -> str:
    runs = [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]
    labels = [lb for lb in ("plain", "etd", "refined", "tight")
              if any(load_samples(out_dir / folder_name(g, d, se, lb)) is not None
                     for g, d, se in runs)]
    cols = []
    for lb in labels:
        cols += [f"{lb} @1e-3", f"{lb} @1e-4"] if lb in ("plain", "etd") else [lb, f"{lb}: refined"]
    rows = [f"# The rollout against a 16x finer fixed step, {n}-sample Monte-Carlo sweeps, paper "
            f"motion {duration:g} s (benchmarks/accuracy_study.py)", "",
            "Per run: flagged (resolved False) / wrong = unflagged and off by > 1 % in mean z_c "
            "from the fine run / largest relative error among the unflagged. plain: the default "
            "RolloutConfig() (RK4 + estimate, 2 substeps, no refinement); etd: "
            "RolloutConfig(solver=ETDRK4(), substeps=1); each judged at its tolerance 1e-3 and, "
            "re-thresholding its local_error metric, at 1e-4; refined / tight: in-scan "
            "refinement at 16 substeps, tolerance 1e-3 / 1e-4 (refined: samples (ticks)); fine: "
            "32 RK4 substeps (the reference). sensors: the prototype's (x1 quantised to 9e-5 m) "
            "or the same unquantised (same noise). Samples: those of the sweep's spec that both "
            "the config's run and the reference hold (a partial sweep counts the chunks done).",
            "", "| gains | distribution | sensors | samples | " + " | ".join(cols)
            + " | fine: flagged |", "|---|---|---|---:|" + "---|" * len(cols) + "---:|"]
    for gname, dist, sens in runs:
        res = {}
        for label in labels + ["fine"]:
            got = load_samples(out_dir / folder_name(gname, dist, sens, label))
            if got is not None:
                res[label] = got
        if "fine" not in res or len(res) < 2:
            continue
        n_common = min(len(_common(res[lb], res["fine"])[0]["sample_index"])
                       for lb in res if lb != "fine")

        def stats(a, tol=None):
            a, rel = _rel_error(a, res["fine"])
            unfl = ~_flagged(a, tol)
            wrong = int(np.sum(unfl & (rel > 0.01)))
            worst = float(np.max(rel[unfl])) if unfl.any() else float("nan")
            return f"{int((~unfl).sum())} / {wrong} / {worst:.1e}" + (
                "" if len(rel) == n_common else f" ({len(rel)} samples)")

        def refined(a):
            rt = a["metric/refined_ticks"]
            return f"{int(np.sum(rt > 0))} ({int(np.sum(rt))})"

        cells = [gname, dist, sens, str(n_common)]
        for label in labels:
            if label not in res:
                cells += ["-", "-"]
            elif label in ("plain", "etd"):
                cells += [stats(res[label]), stats(res[label], 1e-4)]
            else:
                cells += [stats(res[label]), refined(res[label])]
        cells.append(str(int(np.sum(~res["fine"]["metric/resolved"].astype(bool)))))
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def sample_setup(gname: str, dist: str, i: int, n: int, duration: float,
                 sensors: str = "prototype"):
    """One sweep sample on its own: (controller, params, sensors, noise key, reference samples,
    gains), exactly as the sweep's chunk program builds its row."""
    from ups3s_jax.rollout import RolloutConfig, reference_samples
    from ups3s_jax.sweeps.runner import resolve_inputs
    from ups3s_jax.sweeps.spec import apply_values, sample_points
    controller, gains = controller_and_gains(gname)
    inp = resolve_inputs(spec_for(dist, n), controller, gains, duration=duration,
                         reference=None, t_start=1.0, sensors=sensors_for(sensors),
                         config=RolloutConfig(), nominal=None, chunk_size=64)
    pts = sample_points(inp.spec, np.array([i]), inp.nominal, inp.sensors, inp.dtype)
    pb, sb = apply_values(pts["values"], inp.nominal, inp.sensors, 1)
    row = lambda tree: jax.tree.map(lambda a: jnp.asarray(a[0]), tree)  # noqa: E731
    return (inp.controller, row(pb), row(sb), jnp.asarray(pts["noise_keys"][0]),
            reference_samples(inp.reference, inp.nominal),
            jax.tree.map(lambda a: jnp.asarray(a, inp.dtype), inp.gains))


def _mean_zc(controller, p, sensors, key, refs, gains, config, yaw_offset=0.0):
    """mean z_c from 1 s and the largest tick estimate of one closed loop from rest, the start's
    yaw offset by ``yaw_offset`` rad."""
    from ups3s_jax.metrics import comprehensive_error
    from ups3s_jax.plant import initial_state
    state0 = initial_state(refs.q[0], p, config.plant)
    state0 = state0._replace(q=state0.q + jnp.asarray([0.0, 0.0, yaw_offset]))
    tr = _run_closed_loop_jit()(p, controller, gains, refs, state0, key, sensors, config)
    z = np.asarray(comprehensive_error(tr))
    return float(z[np.asarray(tr.t) >= 1.0].mean()), float(np.nanmax(tr.local_error))


@functools.lru_cache(maxsize=None)
def _run_closed_loop_jit():
    from ups3s_jax.rollout import run_closed_loop
    return jax.jit(run_closed_loop, static_argnames=("controller", "config"))


def conditioning_table(out_dir: pathlib.Path, n: int, duration: float,
                       controls: int = 2) -> str:
    """Part 1b (module docstring): every prototype-sensor sample the default gets wrong by
    more than 1 % without flagging it, run on its own, and ``controls`` samples it gets right
    (the unflagged ones with the lowest chamber pressure, the regime of the wrong ones); cached
    per sample in OUT_DIR/conditioning.json."""
    from ups3s_jax.rollout import RESOLVED_ERROR
    cache_path = out_dir / "conditioning.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    cfgs = configs()
    rows = [f"# Samples the default gets wrong without flagging them, run on their own ({n} x {duration:g} s sweeps; "
            "benchmarks/accuracy_study.py --parts conditioning)", "",
            "rel: |mean z_c - reference| / reference, reference 32 RK4 substeps, prototype "
            "sensors (x1 quantised to 9e-5 m). perturbed: the largest rel of the reference "
            "with the start's yaw offset by " + ", ".join(f"{d:g}" for d in PERTURBATIONS)
            + " rad. unquantised: the same plant, noise and gains with the quantiser off (its "
            "own reference). flagged: the default's diagnostic (largest tick estimate > "
            f"{RESOLVED_ERROR:g}). control: samples the default gets right (unflagged, the "
            f"{controls} with the lowest chamber pressure per sweep).", "",
            "| gains | distribution | sample | E' (Pa) | flagged (estimate) | default rel | "
            "reference perturbed: largest rel | unquantised: flagged (estimate) | "
            "unquantised: default rel |", "|---|---|---:|---:|---|---:|---:|---|---:|"]
    for gname, dist, _ in sweep_order(None):
        fine = load_samples(out_dir / folder_name(gname, dist, "prototype", "fine"))
        plain = load_samples(out_dir / folder_name(gname, dist, "prototype", "plain"))
        if fine is None or plain is None:
            continue
        a, rel = _rel_error(plain, fine)
        good = np.flatnonzero((rel <= 0.01) & ~_flagged(a))
        missed = np.flatnonzero((rel > 0.01) & ~_flagged(a))
        control = good[np.argsort(a["metric/min_pressure"][good])[:controls]] \
            if missed.size else good[:0]
        for j, kind in [(j, "") for j in missed] + \
                [(j, " (control)") for j in control]:
            i = int(a["sample_index"][j])
            tag = f"{gname}|{dist}|{i}|{n}|{duration:g}"
            if tag not in cache:
                c, p, s, key, refs, g = sample_setup(gname, dist, i, n, duration)
                s0 = s._replace(displacement_resolution=jnp.zeros_like(
                    s.displacement_resolution))
                ref, _ = _mean_zc(c, p, s, key, refs, g, cfgs["fine"])
                pert = [_mean_zc(c, p, s, key, refs, g, cfgs["fine"], d)[0]
                        for d in PERTURBATIONS]
                ref0, _ = _mean_zc(c, p, s0, key, refs, g, cfgs["fine"])
                plain0, est0 = _mean_zc(c, p, s0, key, refs, g, cfgs["plain"])
                cache[tag] = {"modulus": float(p.bulk_modulus), "ref": ref, "perturbed": pert,
                              "ref_unquantised": ref0, "plain_unquantised": plain0,
                              "estimate_unquantised": est0}
                cache_path.write_text(json.dumps(cache, indent=1))
            r = cache[tag]
            fl = not bool(a["metric/resolved"][j])
            fl0 = r["estimate_unquantised"] > RESOLVED_ERROR
            moved = max(abs(x / r["ref"] - 1) for x in r["perturbed"])
            rows.append(
                f"| {gname} | {dist} | {i}{kind} | {r['modulus']:.2e} | "
                f"{'yes' if fl else 'no'} ({a['metric/local_error'][j]:.1e}) | {rel[j]:.1e} | "
                f"{moved:.1e} | {'yes' if fl0 else 'no'} ({r['estimate_unquantised']:.1e}) | "
                f"{abs(r['plain_unquantised'] / r['ref_unquantised'] - 1):.1e} |")
            print(rows[-1], flush=True)
    return "\n".join(rows) + "\n"


def _radau_cached(path: pathlib.Path, compute, cached_only: bool = False):
    """Radau result cached in ``path`` (npz of the PlantState fields, wall time): the fixed-step
    configs can be compared again without rerunning the stiff solver. ``cached_only``: None
    where there is no cache."""
    from ups3s_jax.plant import PlantState
    if path.exists():
        d = np.load(path)
        return PlantState(*(d[k] for k in PlantState._fields)), float(d["wall_s"])
    if cached_only:
        return None, None
    t0 = time.perf_counter()
    states = compute()
    wall = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, wall_s=wall, **{k: np.asarray(getattr(states, k)) for k in PlantState._fields})
    return PlantState(*(np.asarray(getattr(states, k)) for k in PlantState._fields)), wall


def radau_table(duration: float, out_dir: pathlib.Path, labels=("plain", "rk4"),
                moduli=(1e8, 2e8, 7e8, 1.4e9), cached_only: bool = False) -> str:
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller
    from ups3s_jax.plant import initial_state
    from ups3s_jax.references import paper_motion
    from ups3s_jax.rollout import reference_samples, run_closed_loop
    from ups3s_jax.sensors import SensorConfig
    from ups3s_jax.simulation import control_times
    from ups3s_jax.validation import (closed_loop_radau, open_loop_fixed_step, open_loop_radau,
                                      open_loop_test_input)

    n = int(round(duration / 1e-3))
    cfgs = configs()
    lines = [f"# Against scipy Radau (rtol 1e-9), {duration:g} s (benchmarks/accuracy_study.py)",
             "", "Open loop: the zero-mean valve sine of `validation.open_loop_test_input` "
             "(amplitude 0.2); closed loop: hand-set PID, paper motion, ideal sensors. Max over "
             "the run of |fixed step - Radau|; resolved: the rollout's own diagnostic (largest "
             "scaled tick estimate).", "",
             "| loop | E' (Pa) | config | max attitude dev (rad) | max pressure dev (Pa) | "
             "resolved (estimate) | Radau wall (s) |", "|---|---|---|---:|---:|---|---:|"]
    pid = get_controller("pid")
    for modulus in moduli:
        p = ups.default_params().replace(bulk_modulus=jnp.asarray(modulus))
        # open loop
        state0 = initial_state(ups.home_attitude(p), p)
        u = open_loop_test_input(jnp.arange(n) * 1e-3, state0.spool_position, amplitude=0.2)
        stiff, t_radau = _radau_cached(out_dir / f"radau_open_{modulus:.1e}_{duration:g}s.npz",
                                       lambda: open_loop_radau(p, state0, u), cached_only)
        for label in (labels if stiff is not None else ()):
            fixed, err = jax.jit(open_loop_fixed_step, static_argnames=("rollout",))(
                p, state0, u, rollout=cfgs[label])
            dq = float(np.max(np.abs(np.asarray(fixed.q) - stiff.q)))
            dp = float(max(np.max(np.abs(np.asarray(fixed.pressure_a) - stiff.pressure_a)),
                           np.max(np.abs(np.asarray(fixed.pressure_b) - stiff.pressure_b))))
            emax = float(jnp.max(err))
            res = "-" if not np.isfinite(emax) else f"{emax <= cfgs[label].error_tolerance} ({emax:.1e})"
            lines.append(f"| open | {modulus:.1e} | {label} | {dq:.2e} | {dp:.2e} | "
                         f"{res} | {t_radau:.0f} |")
        # closed loop, PID, ideal sensors
        ref = paper_motion(control_times(duration, 1e-3))
        refs = reference_samples(ref, p)
        state0 = initial_state(ref.q[0], p)
        states, t_radau = _radau_cached(
            out_dir / f"radau_closed_{modulus:.1e}_{duration:g}s.npz",
            lambda: closed_loop_radau(p, pid, pid.default_gains(), refs, state0)[0], cached_only)
        for loop, got in (("open", stiff), ("closed (PID)", states)):
            if got is None:
                lines.append(f"| {loop} | {modulus:.1e} | - | not run | | | |")
        for label in (labels if states is not None else ()):
            tr = jax.jit(run_closed_loop, static_argnames=("controller", "config"))(
                p, pid, pid.default_gains(), refs, state0, jax.random.PRNGKey(0),
                SensorConfig.ideal(), cfgs[label])
            dq = float(np.max(np.abs(np.asarray(tr.q) - states.q)))
            dp = float(max(np.max(np.abs(np.asarray(tr.pressure_a) - states.pressure_a)),
                           np.max(np.abs(np.asarray(tr.pressure_b) - states.pressure_b))))
            emax = float(jnp.nanmax(tr.local_error)) if bool(jnp.any(jnp.isfinite(
                tr.local_error))) else float("nan")
            res = "-" if not np.isfinite(emax) else f"{bool(tr.resolved)} ({emax:.1e})"
            lines.append(f"| closed (PID) | {modulus:.1e} | {label} | {dq:.2e} | {dp:.2e} | "
                         f"{res} | {t_radau:.0f} |")
        print("\n".join(lines[-2 * len(labels):]), flush=True)
    if any("not run" in line for line in lines):
        lines.append("")
        lines.append("Rows marked 'not run': no cached Radau run (--table-only).")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="/tmp/accuracy_study")
    ap.add_argument("--n-samples", type=int, default=256)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--radau-duration", type=float, default=2.0)
    ap.add_argument("--parts", default="sweeps,radau")
    ap.add_argument("--configs", default="fine,plain,refined")
    ap.add_argument("--radau-configs", default="plain,rk4,etd,fine")
    ap.add_argument("--sweeps", default=None, help="order of the sweeps, e.g. "
                    "compound_tuned:standard,pid_hand-set:wider (default: all)")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out_dir)
    parts = a.parts.split(",")
    if "sweeps" in parts:
        if not a.table_only:
            run_sweeps(out, a.n_samples, a.duration, tuple(a.configs.split(",")),
                       sweep_order(a.sweeps))
        text = sweep_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_sweeps.md").write_text(text)
        print(text, flush=True)
    if "conditioning" in parts:
        text = conditioning_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_conditioning.md").write_text(text)
        print(text, flush=True)
    if "radau" in parts:
        text = radau_table(a.radau_duration, out, tuple(a.radau_configs.split(",")),
                           cached_only=a.table_only)
        (HERE / "results" / "accuracy_radau.md").write_text(text)
        print(text, flush=True)


if __name__ == "__main__":
    main()
