"""Does the default rollout resolve every plant the sweeps and the tuner visit? (issue 14 item 4)

Part 1, sweeps: Monte-Carlo sweeps (hand-set compound, hand-set PID, and the nominal-tuned
compound gains of ``benchmarks/results/tuning_nominal_vs_robust_compound_gains.json``) on the
standard distributions (``sweeps.standard``) and on wider ones (bulk modulus log-uniform down to
1e8 Pa, payload log-uniform up to 3x), each run in several configs on the same plants and noise
(``configs()``; ``--configs``):
  * plain     the default RolloutConfig (RK4Embedded, 2 substeps, the diagnostic flags),
  * noswitch  the same without the friction switching estimate (the default's diagnostic
              before 2026-12-24: the embedded estimate alone; the same states),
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

Part 1c, the restated 1 % rule (run with the sweeps' table): a sample that fails the plain
rule (unflagged and off by more than 1 % from the fine run) is run again on its own, as an
ensemble of its own fine reference with the start's yaw offset by ``ENSEMBLE_OFFSETS`` (8
members, both signs, 1e-7 .. 1e-4 rad; the same plant, noise and gains). It is
*ill-conditioned* when some member is more than 1 % from the unperturbed reference: then the
model does not determine its mean z_c to 1 %, and the default counts as right when it lies
within the ensemble's range (reference included) widened by the 1 % band on each side; else
the plain 1 % rule stands and it counts as wrong. Only the samples failing the plain rule are
run, so it stays cheap; cached per sample in OUT_DIR/ensemble.json.

Part 1d, a sharper estimate (``--parts sharper``, item (c) of the verification): on the ticks
whose embedded estimate flags a sample, the step-doubling estimate of the default tick's own
error (the tick again at twice the substeps); table benchmarks/results/accuracy_sharper.md.
Part 1e, the tolerance and the tuner (``--parts tuner``): the methods benchmark's compound
problem tuned at tolerance 1e-3 and 8e-4; table benchmarks/results/accuracy_tuner.md.
Part 1f, friction reversals (``--parts reversal``): on a few sweep samples and the nominal plants,
the default tick's true local error at the ticks where a leg's velocity reverses against the
embedded estimate alone and against the default's estimate (with the friction switching
estimate), and the default with those ticks at 32 substeps; table
benchmarks/results/accuracy_reversal.md.

Part 1i, the conditioning check (``--parts twins``): each sweep again with the default and
``ups3s_jax.conditioning.ConditioningCheck()`` (two twins per sample, start yaw -1e-5 / +1e-5
rad), judged against the fine run with both flags (step and conditioning); table
benchmarks/results/accuracy_twins.md.

Part 1h, flags with and without the switching estimate (``--parts flags``): per sweep of
OUT_DIR run with both plain and noswitch; table benchmarks/results/accuracy_flags_switch.md.
Part 1g, the refinement branch under vmap (``--parts switch-batch``, run with ``--duration 2``):
how often a 256-sample batch takes the refinement branch with RolloutConfig(refine_substeps=16)
with and without the friction switching estimate; table benchmarks/results/accuracy_switch_batch.md.

Part 2, stiff reference: open loop (the zero-mean valve sine of ``validation``) and closed loop
(PID, paper motion, ideal sensors) against scipy Radau at rtol 1e-9, at E' = 1e8, 2e8, 7e8 and
1.4e9 Pa: max attitude and pressure deviation of the configs ``--radau-configs`` (closed loop:
and the relative error of mean z_c from 1 s). The Radau runs are cached in OUT_DIR;
``--table-only`` tabulates the cached ones.

Part 2b, drift (``--parts drift``, the first of ``--radau-moduli`` at ``--radau-duration``): the
closed loop's cached Radau run against 2-64 substeps in mean z_c and per second, the default
tick's true local error against its estimate (at friction reversals and elsewhere), restarts
and perturbed starts of the 32-substep run, and the yaw time shift (``drift_table``); table
benchmarks/results/accuracy_drift_<T>s_<E'>.md.

    python benchmarks/accuracy_study.py [--n-samples 256] [--duration 10] [--radau-duration 2]
        [--out-dir /tmp/accuracy_study] [--parts sweeps,conditioning,sharper,tuner,radau,drift,reversal,switch-batch]
        [--configs fine,plain,noswitch,etd] [--sweeps compound_tuned:standard[:unquantised],...]
        [--sweeps-table accuracy_sweeps.md]
        [--radau-configs plain,etd,fine] [--table-only]

Sweep folders under OUT_DIR resume (a rerun recomputes nothing finished, chunk by chunk). Tables
go to benchmarks/results/accuracy_sweeps.md (with accuracy_ensemble.md), accuracy_conditioning.md,
accuracy_sharper.md, accuracy_tuner.md and accuracy_radau.md (2 s; other durations
accuracy_radau_<T>s.md).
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
# the perturbed ensemble of the restated rule (module docstring, part 1c): start yaw offsets of
# both signs, rad, all far below the inclinometer noise (5.6e-4 rad)
ENSEMBLE_OFFSETS = (-1e-4, -1e-5, -1e-6, -1e-7, 1e-7, 1e-6, 1e-5, 1e-4)
WRONG = 0.01   # the 1 % band in mean z_c (issue 14 item 4)


def configs():
    from ups3s_jax.integrate import ETDRK4, RK4, RK4Embedded
    from ups3s_jax.rollout import RolloutConfig
    return {"plain": RolloutConfig(),                       # the default: flag, no refinement
            # the default with the conditioning check (two twins per sample; part 1i)
            "twins": RolloutConfig(),
            # the default's diagnostic before the friction switching estimate (2026-12-24):
            # the same states (to round-off), the embedded estimate alone
            "noswitch": RolloutConfig(switch_estimate=False),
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
    """Each config of ``which`` on each sweep of ``order`` into OUT_DIR/<sweep>_<config>
    (resumable; a finished folder is skipped); "twins" is the default with the conditioning
    check (``ups3s_jax.conditioning.ConditioningCheck()``, part 1i)."""
    from ups3s_jax.conditioning import ConditioningCheck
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
                          sensors=sensors_for(sens),
                          conditioning=ConditioningCheck() if label == "twins" else None)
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


TABLE_TOLS = {"plain": (1e-3, 8e-4, 1e-4), "noswitch": (1e-3, 8e-4), "etd": (1e-3, 1e-4)}


def sweep_table(out_dir: pathlib.Path, n: int, duration: float, ensemble: dict | None = None) -> str:
    ensemble = {} if ensemble is None else ensemble
    runs = [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]
    labels = [lb for lb in ("plain", "noswitch", "etd", "refined", "tight")
              if any(load_samples(out_dir / folder_name(g, d, se, lb)) is not None
                     for g, d, se in runs)]
    cols = []
    for lb in labels:
        cols += ([f"{lb} @{t:.0e}".replace("e-0", "e-") for t in TABLE_TOLS[lb]]
                 if lb in TABLE_TOLS else [lb, f"{lb}: refined"])
    rows = [f"# The rollout against a 16x finer fixed step, {n}-sample Monte-Carlo sweeps, paper "
            f"motion {duration:g} s (benchmarks/accuracy_study.py)", "",
            "Per run: flagged (resolved False) / wrong = unflagged and off by > 1 % in mean z_c "
            "from the fine run / wrong by the restated rule (an ill-conditioned sample, whose "
            "perturbed fine-reference ensemble spreads beyond 1 %, is wrong only outside the "
            "ensemble's range widened by 1 %; module docstring, part 1c) / largest relative "
            "error among the unflagged. plain: the default "
            "RolloutConfig() (RK4 + estimate, 2 substeps, no refinement; since 2026-12-24 the "
            "estimate includes the friction switching estimate); noswitch: the same with "
            "switch_estimate=False (the embedded estimate alone, the default before); etd: "
            "RolloutConfig(solver=ETDRK4(), substeps=1); each judged at its tolerance 1e-3 and, "
            "re-thresholding its local_error metric, at 8e-4 and 1e-4; refined / tight: in-scan "
            "refinement at 16 substeps, tolerance 1e-3 / 1e-4 (refined: samples (ticks)); fine: "
            "32 RK4 substeps (the reference). sensors: the prototype's (x1 quantised to 9e-5 m) "
            "or the same unquantised (same noise). ill-cond.: samples failing the plain rule "
            "(any config and tolerance shown) whose ensemble spreads beyond 1 %, of those "
            "failing it. Samples: those of the sweep's spec that both "
            "the config's run and the reference hold (a partial sweep counts the chunks done).",
            "", "| gains | distribution | sensors | samples | " + " | ".join(cols)
            + " | ill-cond. | fine: flagged |", "|---|---|---|---:|" + "---|" * len(cols) + "---|---:|"]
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
        failing, ill = set(), set()

        def stats(a, tol=None):
            a, rel = _rel_error(a, res["fine"])
            unfl = ~_flagged(a, tol)
            bad = np.flatnonzero(unfl & (rel > WRONG))
            restated = 0
            for j in bad:
                i = int(a["sample_index"][j])
                entry = ensemble.get(_tag(gname, dist, sens, i, n, duration))
                failing.add(i)
                if entry is None:
                    restated = "?"
                    continue
                is_ill, wrong = restated_wrong(float(a["metric/zc_mean"][j]), entry)
                if is_ill:
                    ill.add(i)
                if restated != "?":
                    restated += int(wrong)
            worst = float(np.max(rel[unfl])) if unfl.any() else float("nan")
            return f"{int((~unfl).sum())} / {bad.size} / {restated} / {worst:.1e}" + (
                "" if len(rel) == n_common else f" ({len(rel)} samples)")

        def refined(a):
            rt = a["metric/refined_ticks"]
            return f"{int(np.sum(rt > 0))} ({int(np.sum(rt))})"

        cells = [gname, dist, sens, str(n_common)]
        for label in labels:
            if label not in res:
                cells += ["-"] * (len(TABLE_TOLS[label]) if label in TABLE_TOLS else 2)
            elif label in TABLE_TOLS:
                cells += [stats(res[label], None if t == 1e-3 else t) for t in TABLE_TOLS[label]]
            else:
                cells += [stats(res[label]), refined(res[label])]
        cells.append(f"{len(ill)} of {len(failing)}")
        cells.append(str(int(np.sum(~res["fine"]["metric/resolved"].astype(bool)))))
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def flags_table(out_dir: pathlib.Path, n: int, duration: float) -> str:
    """``--parts flags``: per sweep of OUT_DIR with both a plain and a noswitch run, the samples
    flagged with the friction switching estimate (plain, the default) and without it (noswitch),
    at the tolerance 1e-3, with no fine reference needed: the states are the same (to 1 ulp)
    and the default's estimate is the larger, so it only adds flags. Where the sweep has a fine
    run too, the newly flagged samples (flagged only by the switching estimate: the embedded
    estimate alone is within the tolerance) are judged against it: right (within 1 % in mean
    z_c: false flags for the 1 % rule) or wrong, and their largest relative error."""
    rows = [f"# Flags with and without the friction switching estimate ({n} x {duration:g} s "
            "sweeps; benchmarks/accuracy_study.py --parts flags)", "",
            "plain: the default RolloutConfig() (the tick's estimate includes the friction "
            "switching estimate); noswitch: RolloutConfig(switch_estimate=False), the embedded "
            "estimate alone (the default before 2026-12-24); the same plants, noise and gains. "
            "newly flagged vs fine: of the samples flagged only by the switching estimate, "
            "those within 1 % in mean z_c of the fine run (32 RK4 substeps; false flags for the "
            "1 % rule) / those off by more, and the largest relative error among them ('-': no "
            "fine run).", "",
            "| gains | distribution | sensors | samples | flagged: noswitch / plain | "
            "newly flagged | unflagged by plain | newly flagged vs fine: right / wrong (largest "
            "error) |", "|---|---|---|---:|---|---:|---:|---|"]
    for gname, dist, sens in [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]:
        runs = [load_samples(out_dir / folder_name(gname, dist, sens, lb))
                for lb in ("plain", "noswitch")]
        if any(r is None for r in runs):
            continue
        a, b = _common(*runs)
        fa, fb = _flagged(a), _flagged(b)
        new = fa & ~fb
        fine = load_samples(out_dir / folder_name(gname, dist, sens, "fine"))
        judged = "-"
        if fine is not None:
            a2, rel = _rel_error(a, fine)
            keep = np.isin(a["sample_index"], a2["sample_index"])
            new2 = new[keep]
            r = rel[new2]
            judged = (f"{int(np.sum(r <= WRONG))} / {int(np.sum(r > WRONG))} "
                      f"({np.max(r):.1e})" if r.size else "0 / 0")
            if keep.sum() < len(keep):
                judged += f" ({int(keep.sum())} samples)"
        rows.append(f"| {gname} | {dist} | {sens} | {len(fa)} | {int(fb.sum())} / "
                    f"{int(fa.sum())} | {int(new.sum())} | {int((fb & ~fa).sum())} | {judged} |")
    return "\n".join(rows) + "\n"


def twins_table(out_dir: pathlib.Path, n: int, duration: float) -> str:
    """The table of ``--parts twins``: per sweep with a twins run and a fine run, the default
    judged with both flags, the step's (``resolved``) and the conditioning check's
    (``well_conditioned``), by the plain 1 % rule against the fine run (32 RK4 substeps)."""
    rows = [f"# The default with the conditioning check against a 16x finer step ({n} x "
            f"{duration:g} s sweeps; benchmarks/accuracy_study.py --parts twins)", "",
            "Each sample run by the default RolloutConfig() with two twins (the start's yaw "
            "offset by -1e-5 and +1e-5 rad; ups3s_jax.conditioning.ConditioningCheck(), "
            "tolerance 5e-3 in relative mean z_c) and judged against the fine run (32 RK4 "
            "substeps, the same plants and noise) by the plain 1 % rule. unresolved: the step's "
            "in-scan diagnostic flags it (resolved False); ill-cond.: the check flags it "
            "(spread > 5e-3); flagged: either. wrong: not flagged and off by more than 1 % in "
            "mean z_c (from 1 s). ill-cond. only: flagged by the check alone, right (within 1 "
            "%: false flags for the 1 % rule) / wrong (caught by the check alone). Spread of "
            "the unflagged: largest twin spread among the samples neither flag marks.", "",
            "| gains | distribution | sensors | samples | unresolved | ill-cond. | flagged | "
            "wrong (unflagged, > 1 %) | largest error of the unflagged | ill-cond. only: right "
            "/ wrong | spread of the unflagged: max |", "|---|---|---|---:|---:|---:|---:|---:|"
            "---:|---|---:|"]
    for gname, dist, sens in [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]:
        twins = load_samples(out_dir / folder_name(gname, dist, sens, "twins"))
        fine = load_samples(out_dir / folder_name(gname, dist, sens, "fine"))
        if twins is None or fine is None:
            continue
        a, rel = _rel_error(twins, fine)
        unresolved = _flagged(a)
        ill = ~a["metric/well_conditioned"].astype(bool) & ~a["metric/diverged"].astype(bool)
        flagged = unresolved | ill
        r = rel[~flagged]
        only = ill & ~unresolved
        spread = a["metric/zc_mean_spread"][~flagged]
        rows.append(f"| {gname} | {dist} | {sens} | {len(rel)} | {int(unresolved.sum())} | "
                    f"{int(ill.sum())} | {int(flagged.sum())} | {int(np.sum(r > WRONG))} | "
                    f"{np.max(r) if r.size else float('nan'):.1e} | "
                    f"{int(np.sum(only & (rel <= WRONG)))} / {int(np.sum(only & (rel > WRONG)))}"
                    f" | {np.nanmax(spread) if spread.size else float('nan'):.1e} |")
    return "\n".join(rows) + "\n"


def _default_vs_fine(out_dir: pathlib.Path):
    """(gains, distribution, sensors, the default's samples, their relative error from the
    fine run) for every sweep of OUT_DIR with both runs."""
    for gname, dist, sens in [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]:
        fine = load_samples(out_dir / folder_name(gname, dist, sens, "fine"))
        plain = load_samples(out_dir / folder_name(gname, dist, sens, "plain"))
        if fine is not None and plain is not None:
            yield (gname, dist, sens, *_rel_error(plain, fine))


def newly_unflagged_wrong(out_dir: pathlib.Path, n: int, duration: float, sharper: dict):
    """[(gains, distribution, sensors, sample)] that the step-doubling check unflags at some
    tolerance of ``SHARPER_TOLS`` and that are > 1 % off (they need an ensemble)."""
    out = []
    for gname, dist, sens, a, rel in _default_vs_fine(out_dir):
        for j in np.flatnonzero(rel > WRONG):
            e = sharper.get(_tag(gname, dist, sens, int(a["sample_index"][j]), n, duration))
            if e is not None and (any(e["at"][f"{t:g}"] <= t for t in SHARPER_TOLS)
                                  or e["richardson_max"] <= 1e-3):
                out.append((gname, dist, sens, int(a["sample_index"][j])))
    return out


def sharper_table(out_dir: pathlib.Path, n: int, duration: float, ensemble: dict,
                  sharper: dict) -> str:
    """Item (c): flags and wrong samples of the default with the embedded estimate alone and
    with the step-doubling check on the flagged ticks (a sample stays flagged only if some tick
    whose embedded estimate exceeds the tolerance has a step-doubling estimate above it too)."""
    rows = [f"# A sharper estimate on the flagged ticks: step doubling ({n} x {duration:g} s sweeps; "
            "benchmarks/accuracy_study.py --parts sharper)", "",
            "Per tick whose embedded (third-order FSAL) estimate exceeds the tolerance, the "
            "tick again from the same state and input at 4 RK4 substeps; (y_2 - y_4) 16/15 "
            "estimates the 2-substep tick's own local error (RK4's tick error ~ C H^5 / m^4 at "
            "m substeps), scaled as the embedded estimate. Cells: flagged / wrong (plain 1 % "
            "rule) / wrong by the restated rule (part 1c; '?': no ensemble for a newly "
            "unflagged wrong sample) / largest relative error among the unflagged.", "",
            "'every tick': the step-doubling estimate of every tick replaces the embedded one "
            "(only where every sample of the sweep was checked).", "",
            "| gains | distribution | sensors | " + " | ".join(
                f"embedded @{t:.0e} | step doubling on its flagged ticks @{t:.0e}".replace(
                    "e-0", "e-") for t in SHARPER_TOLS)
            + " | step doubling, every tick @1e-3 |",
            "|---|---|---|" + "---|---|" * len(SHARPER_TOLS) + "---|"]
    for gname, dist, sens, a, rel in _default_vs_fine(out_dir):
        tags = [_tag(gname, dist, sens, int(i), n, duration) for i in a["sample_index"]]
        cells = [gname, dist, sens]
        for tol in SHARPER_TOLS:
            emb_flag = _flagged(a, None if tol == 1e-3 else tol)
            missing = [t for t, fl in zip(tags, emb_flag) if fl and t not in sharper]
            if missing:
                cells += [f"{emb_flag.sum()} flagged", f"{len(missing)} samples not checked"]
                continue
            sharp_flag = np.array([fl and (a["metric/diverged"][j]
                                           or sharper[t]["at"][f"{tol:g}"] > tol)
                                   for j, (t, fl) in enumerate(zip(tags, emb_flag))], bool)
            for flag in (emb_flag, sharp_flag):
                cells.append(_flag_cell(flag, a, rel, tags, ensemble))
        if all(t in sharper for t in tags):
            every_flag = np.array([bool(a["metric/diverged"][j]) or
                                   sharper[t]["richardson_max"] > 1e-3
                                   for j, t in enumerate(tags)], bool)
            cells.append(_flag_cell(every_flag, a, rel, tags, ensemble))
        else:
            cells.append("-")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def _flag_cell(flag, a, rel, tags, ensemble) -> str:
    """flagged / wrong / wrong restated / largest unflagged error of a classification."""
    unfl = ~flag
    bad = np.flatnonzero(unfl & (rel > WRONG))
    restated = 0
    for j in bad:
        entry = ensemble.get(tags[j])
        if entry is None:
            restated = "?"
            break
        restated += int(restated_wrong(float(a["metric/zc_mean"][j]), entry)[1])
    worst = float(np.max(rel[unfl])) if unfl.any() else float("nan")
    return f"{int(flag.sum())} / {bad.size} / {restated} / {worst:.1e}"


def sample_setup(gname: str, dist: str, i: int, n: int, duration: float,
                 sensors: str = "prototype"):
    """One sweep sample on its own: (controller, params, sensors, noise key, reference samples,
    gains), exactly as the sweep's chunk program builds its row."""
    c, pb, sb, keys, refs, g = batch_setup(gname, dist, n, duration, sensors, [i])
    row = lambda tree: jax.tree.map(lambda a: a[0], tree)  # noqa: E731
    return c, row(pb), row(sb), keys[0], refs, g


def batch_setup(gname: str, dist: str, n: int, duration: float, sensors: str = "prototype",
                indices=None):
    """Samples ``indices`` (default all ``n``) of a sweep as one batch, as the sweep's chunk
    program builds them: (controller, batched params, batched sensors, noise keys (m, 2),
    reference samples, gains)."""
    from ups3s_jax.rollout import RolloutConfig, reference_samples
    from ups3s_jax.sweeps.runner import resolve_inputs
    from ups3s_jax.sweeps.spec import apply_values, sample_points
    controller, gains = controller_and_gains(gname)
    inp = resolve_inputs(spec_for(dist, n), controller, gains, duration=duration,
                         reference=None, t_start=1.0, sensors=sensors_for(sensors),
                         config=RolloutConfig(), nominal=None, chunk_size=64)
    idx = np.arange(n) if indices is None else np.asarray(indices)
    pts = sample_points(inp.spec, idx, inp.nominal, inp.sensors, inp.dtype)
    pb, sb = apply_values(pts["values"], inp.nominal, inp.sensors, len(idx))
    return (inp.controller, jax.tree.map(jnp.asarray, pb), jax.tree.map(jnp.asarray, sb),
            jnp.asarray(pts["noise_keys"]), reference_samples(inp.reference, inp.nominal),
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


def _tag(gname, dist, sens, i, n, duration) -> str:
    return f"{gname}|{dist}|{sens}|{i}|{n}|{duration:g}"


def ensemble_check(out_dir: pathlib.Path, n: int, duration: float,
                   labels=("plain", "noswitch", "etd"),
                   compute: bool = True, extra=()) -> dict:
    """Part 1c (module docstring): the perturbed fine-reference ensemble of every sample that a
    config of ``labels`` gets wrong by the plain rule at its tolerance (unflagged, > 1 % off),
    in every sweep of OUT_DIR; cached in OUT_DIR/ensemble.json ({tag: {"sweep_ref", "ref",
    "members"}}: the sweep's fine mean z_c, the same run on its own, and one per offset).
    ``compute`` False: the cache only. ``extra``: more (gains, distribution, sensors, sample)
    to run (the samples a sharper classifier leaves unflagged and > 1 % off)."""
    cache_path = out_dir / "ensemble.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    if not compute:
        return cache
    cfg = configs()["fine"]
    for gname, dist, sens in [(g, d, se) for se in SENSORS for d in DISTRIBUTIONS for g in GAINS]:
        fine = load_samples(out_dir / folder_name(gname, dist, sens, "fine"))
        if fine is None:
            continue
        for label in labels:
            run = load_samples(out_dir / folder_name(gname, dist, sens, label))
            if run is None:
                continue
            a, rel = _rel_error(run, fine)
            _, r = _common(run, fine)
            more = [i for g_, d_, s_, i in extra if (g_, d_, s_) == (gname, dist, sens)
                    and label == "plain"]
            pick = ~_flagged(a) & (rel > WRONG) | np.isin(a["sample_index"], more)
            for j in np.flatnonzero(pick):
                i = int(a["sample_index"][j])
                tag = _tag(gname, dist, sens, i, n, duration)
                if tag in cache:
                    continue
                t0 = time.perf_counter()
                c, p, se, key, refs, g = sample_setup(gname, dist, i, n, duration, sens)
                ref, _ = _mean_zc(c, p, se, key, refs, g, cfg)
                members = [_mean_zc(c, p, se, key, refs, g, cfg, d)[0] for d in ENSEMBLE_OFFSETS]
                cache[tag] = {"sweep_ref": float(r["metric/zc_mean"][j]), "ref": ref,
                              "members": members, "offsets": list(ENSEMBLE_OFFSETS)}
                cache_path.write_text(json.dumps(cache, indent=1))
                print(f"ensemble {tag}: spread {ensemble_spread(cache[tag]):.1e} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return cache


def ensemble_table(ensemble: dict) -> str:
    """The perturbed ensembles of part 1c, one row per sample: each member's relative
    distance from the sweep's reference."""
    offsets = next(iter(ensemble.values()))["offsets"] if ensemble else list(ENSEMBLE_OFFSETS)
    rows = ["# Perturbed fine-reference ensembles of the samples failing the plain 1 % rule "
            "(benchmarks/accuracy_study.py, part 1c)", "",
            "Each member: mean z_c of the sample's 32-substep reference with the start's yaw "
            "offset by the column's rad, relative to the sweep's reference run (own: the same "
            "run alone, unbatched). ill-conditioned: some member more than 1 % away.", "",
            "| gains | distribution | sensors | sample | own | " + " | ".join(
                f"{o:+.0e}" for o in offsets) + " | spread | ill-conditioned |",
            "|---|---|---|---:|---:|" + "---:|" * len(offsets) + "---:|---|"]
    for tag, e in ensemble.items():
        g, d, se, i, _, _ = tag.split("|")
        ref = e["sweep_ref"]
        rows.append(f"| {g} | {d} | {se} | {i} | {e['ref'] / ref - 1:+.1e} | " + " | ".join(
            f"{m / ref - 1:+.1e}" for m in e["members"]) + f" | {ensemble_spread(e):.1e} | "
            f"{'yes' if ensemble_spread(e) > WRONG else 'no'} |")
    return "\n".join(rows) + "\n"


def ensemble_spread(entry) -> float:
    """Largest relative distance of an ensemble member (the unperturbed run on its own
    included) from the sweep's reference."""
    ref = entry["sweep_ref"]
    return max(abs(v / ref - 1) for v in [entry["ref"], *entry["members"]])


def restated_wrong(value: float, entry) -> tuple[bool, bool]:
    """(ill-conditioned, wrong) of a value that fails the plain rule, by the restated rule
    (module docstring, part 1c): ill-conditioned when the ensemble spreads beyond the 1 % band
    about the sweep's reference; then wrong only outside the ensemble's range widened by the
    band; else wrong (the plain rule)."""
    ref = entry["sweep_ref"]
    if ensemble_spread(entry) <= WRONG:
        return False, True
    vals = [ref, entry["ref"], *entry["members"]]
    lo, hi = min(vals) - WRONG * abs(ref), max(vals) + WRONG * abs(ref)
    return True, not (lo <= value <= hi)


@functools.lru_cache(maxsize=None)
def _replay_jit():
    """The default rollout of one sample and, from each tick's start state and input, the
    tick again at 2 and 4 RK4 substeps: (embedded estimate per tick (N,), step-doubling
    (Richardson) estimate of the 2-substep tick's own local error, scaled, per tick (N,), the
    largest difference of the replayed 2-substep tick from the rollout's next state)."""
    from ups3s_jax.integrate import RK4
    from ups3s_jax.plant import initial_state
    from ups3s_jax.rollout import (error_scale, integrate_tick, loop_inputs, loop_start,
                                   loop_ticks, scaled_error)

    def f(p, controller, gains, refs, key, sensors, config):
        state0 = initial_state(refs.q[0], p, config.plant)
        inputs = loop_inputs(refs, key, sensors, state0.q.dtype)
        carry = loop_start(p, controller, gains, state0, inputs, sensors)
        _, (states_c, u, (err, _)) = loop_ticks(p, controller, gains, carry, inputs, sensors,
                                                config)
        coarse = config._replace(solver=RK4(), refine_substeps=0)
        fine = coarse._replace(substeps=2 * config.substeps)

        def one(state_c, u_c):
            y1, _ = integrate_tick(p, state_c, u_c, None, coarse)
            y2, _ = integrate_tick(p, state_c, u_c, None, fine)
            # RK4's local error per tick at m substeps ~ C H^5 / m^4: e(m) = (y_m - y_2m) 16/15
            diff = jax.tree.map(lambda a, b: (a - b) * (16.0 / 15.0), y1, y2)
            return scaled_error(diff, error_scale(state_c, p)), y1

        rich, y1 = jax.vmap(one)(states_c, u)
        replay = jnp.max(jnp.stack([jnp.max(jnp.abs(a[:-1] - b[1:])) for a, b in
                                    zip(jax.tree.leaves(y1), jax.tree.leaves(states_c))]))
        return err, rich, replay

    return jax.jit(f, static_argnames=("controller", "config"))


SHARPER_TOLS = (1e-3, 8e-4)


def sharper_check(out_dir: pathlib.Path, n: int, duration: float, compute: bool = True,
                  every=(), budget_s: float | None = None) -> dict:
    """Item (c): for every sample the default flags at the smallest of ``SHARPER_TOLS`` (every
    sweep of OUT_DIR), the step-doubling estimate of the default's own tick error on the ticks
    the embedded estimate flags: {tag: {"embedded": largest embedded estimate, "at": {tol:
    largest step-doubling estimate over the ticks whose embedded estimate exceeds tol}}};
    cached in OUT_DIR/sharper.json. ``every``: [(gains, distribution, sensors)] whose every
    sample is checked (its "richardson_max", the step-doubling estimate on every tick, is then
    known for the unflagged samples too). The unquantised sweeps (the integrator judged alone)
    go first; ``budget_s``: stop starting samples after this many seconds (the table says
    which sweeps are incomplete)."""
    cache_path = out_dir / "sharper.json"
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    if not compute:
        return cache
    cfg = configs()["plain"]
    t_start = time.perf_counter()
    for gname, dist, sens in [(g, d, se) for se in SENSORS[::-1] for d in DISTRIBUTIONS
                              for g in GAINS]:
        plain = load_samples(out_dir / folder_name(gname, dist, sens, "plain"))
        if plain is None:
            continue
        pick = (np.ones(len(plain["sample_index"]), bool) if (gname, dist, sens) in every
                else _flagged(plain, min(SHARPER_TOLS)))
        for j in np.flatnonzero(pick):
            i = int(plain["sample_index"][j])
            tag = _tag(gname, dist, sens, i, n, duration)
            if tag in cache:
                continue
            if budget_s is not None and time.perf_counter() - t_start > budget_s:
                break
            c, p, se, key, refs, g = sample_setup(gname, dist, i, n, duration, sens)
            err, rich, replay = (np.asarray(x) for x in _replay_jit()(p, c, g, refs, key, se, cfg))
            emb = np.nan_to_num(err, nan=np.inf)
            cache[tag] = {"embedded": float(np.max(emb)),
                          "sweep_embedded": float(plain["metric/local_error"][j]),
                          "replay_diff": float(replay),
                          "at": {f"{t:g}": float(np.max(rich[emb > t], initial=0.0))
                                 for t in SHARPER_TOLS},
                          "richardson_max": float(np.max(rich))}
            if len(cache) % 20 == 0:
                cache_path.write_text(json.dumps(cache, indent=1))
                print(f"sharper: {len(cache)} samples", flush=True)
    cache_path.write_text(json.dumps(cache, indent=1))
    return cache


def tuner_check(tols=(1e-3, 8e-4), max_evals: int = 400, horizon: float = 2.0) -> str:
    """Item (b): the tuning methods' compound problem (``tuning.compare.method_problem``, 2 s,
    ideal sensors, gains boxed to hand-set /10..x10) tuned by each method from the hand-set
    start at each tolerance of the rollout's diagnostic: evaluations, failed evaluations (an
    unresolved rollout counts as failed), best loss."""
    from tuning.compare import method_problem
    from tuning.methods import CMAES, GaussNewton, NelderMead, tune
    rows = [f"# The diagnostic's tolerance and the tuner (benchmarks/accuracy_study.py --parts tuner)", "",
            f"The methods benchmark's compound problem ({horizon:g} s, ideal sensors, bounded), "
            f"hand-set start, seed 0, at most {max_evals} evaluations; failed: diverged or "
            "unresolved rollouts (the trust test).", "",
            "| method | tolerance | evaluations | failed | best loss | stop |",
            "|---|---:|---:|---:|---:|---|"]
    base = method_problem("compound", horizon)
    problems = {tol: base.with_config(base.config._replace(error_tolerance=tol)) for tol in tols}
    programs = {tol: {} for tol in tols}          # compiled once per tolerance
    for method in (GaussNewton(), NelderMead(), CMAES()):
        for tol in tols:
            res = tune(problems[tol], method, max_evals=max_evals, seed=0,
                       programs=programs[tol])
            rows.append(f"| {type(method).__name__} | {tol:g} | {res.n_evals} | {res.n_failed} "
                        f"| {res.best_loss:.6g} | {res.stop_reason} |")
            print(rows[-1], flush=True)
    return "\n".join(rows) + "\n"


def robust_tolerance_count(n: int = 256, duration: float = 2.0, tols=(1e-3, 8e-4)) -> str:
    """Item (b), the robust problem's side: a batch of the robust tuning problem fails when one
    of its 16 samples is unresolved. On n plants of the standard distribution (the sweeps';
    sensors without the quantiser, nominal noise), 2 s rollouts with the hand-set compound
    gains and the robust problem's recommended gains (tuning_methods_robust_gains.json): how
    many exceed each tolerance, and the chance that a batch of 16 holds one."""
    from ups3s_jax.sweeps import run_sweep
    gains_path = HERE / "results" / "tuning_methods_robust_gains.json"
    robust = json.loads(gains_path.read_text())
    rows = ["# The tolerance and the robust tuning problem's batches (benchmarks/accuracy_study.py "
            "--parts robust-tol)", "",
            f"{n} plants of the standard distribution, {duration:g} s of the paper motion, "
            "sensors without the quantiser (nominal noise), default RolloutConfig(); samples "
            "whose largest tick estimate exceeds the tolerance, and 1 - (1 - f)^16, the chance "
            "that a batch of 16 such plants holds one.", "",
            "| gains | " + " | ".join(f"> {t:g}: samples / P(batch of 16)" for t in tols) + " |",
            "|---|" + "---|" * len(tols)]
    for name, gains in (("compound hand-set", None),
                        (f"robust-tuned ({robust['recommended']})", robust["gains"])):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_sweep(spec_for("standard", n), "compound", gains, duration=duration,
                            config=configs()["plain"], refine_substeps=0,
                            sensors=sensors_for("unquantised"))
        le = np.nan_to_num(np.asarray(res.metrics["local_error"]), nan=np.inf)
        cells = [f"{int(np.sum(le > t))} / {1 - (1 - np.mean(le > t)) ** 16:.3f}" for t in tols]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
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
    print(f"Radau {path.name}: {wall:.0f} s", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, wall_s=wall, **{k: np.asarray(getattr(states, k)) for k in PlantState._fields})
    return PlantState(*(np.asarray(getattr(states, k)) for k in PlantState._fields)), wall


def radau_table(duration: float, out_dir: pathlib.Path, labels=("plain", "rk4"),
                moduli=(1e8, 2e8, 7e8, 1.4e9), cached_only: bool = False) -> str:
    import ups3s_jax as ups
    from ups3s_jax.control import get_controller
    from ups3s_jax.metrics import comprehensive_error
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
             "scaled tick estimate); mean z_c rel (closed loop): |mean z_c from 1 s - Radau's| "
             "/ Radau's.", "",
             "| loop | E' (Pa) | config | max attitude dev (rad) | max pressure dev (Pa) | "
             "resolved (estimate) | Radau wall (s) | mean z_c rel |",
             "|---|---|---|---:|---:|---|---:|---:|"]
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
                         f"{res} | {t_radau:.0f} | - |")
        # closed loop, PID, ideal sensors
        ref = paper_motion(control_times(duration, 1e-3))
        refs = reference_samples(ref, p)
        state0 = initial_state(ref.q[0], p)
        states, t_radau = _radau_cached(
            out_dir / f"radau_closed_{modulus:.1e}_{duration:g}s.npz",
            lambda: closed_loop_radau(p, pid, pid.default_gains(), refs, state0)[0], cached_only)
        for loop, got in (("open", stiff), ("closed (PID)", states)):
            if got is None:
                lines.append(f"| {loop} | {modulus:.1e} | - | not run | | | | |")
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
            zc = [float(np.mean(np.asarray(comprehensive_error(jnp.asarray(qq), refs.q))[
                np.asarray(refs.t) >= 1.0])) for qq in (tr.q, states.q)]
            lines.append(f"| closed (PID) | {modulus:.1e} | {label} | {dq:.2e} | {dp:.2e} | "
                         f"{res} | {t_radau:.0f} | {abs(zc[0] / zc[1] - 1):.1e} |")
        print("\n".join(lines[-2 * len(labels):]), flush=True)
    if any("not run" in line for line in lines):
        lines.append("")
        lines.append("Rows marked 'not run': no cached Radau run (--table-only).")
    return "\n".join(lines) + "\n"


def _true_local_error(p, states, u, plain):
    """The default tick's true local error along a run: one ``plain`` tick from each recorded
    state (component form, (N,) leading) with its input, against the run's next state, scaled
    as the diagnostic scales. Returns (true (N-1,), its per-field parts {field: (N-1,)}, the
    tick's own estimate (N-1,), reversal (N-1,): a leg's velocity changes sign over the tick)."""
    from ups3s_jax import rollout as R
    from ups3s_jax.plant import PlantState, plant_outputs_components, state_arrays
    ours, (est, _) = jax.jit(jax.vmap(lambda s, uu: R.integrate_tick(p, s, uu, None, plain)))(
        states, u)
    ours = state_arrays(jax.tree.map(lambda a: a[:-1], ours))
    theirs = state_arrays(jax.tree.map(lambda a: a[1:], states))
    scale = state_arrays(R.error_scale(jax.tree.map(lambda a: a[0], states), p))
    parts = {f: np.max(np.abs(np.asarray(getattr(ours, f)) - np.asarray(getattr(theirs, f)))
                       / np.asarray(getattr(scale, f)), axis=1) for f in PlantState._fields}
    vel = np.asarray(jax.jit(jax.vmap(lambda s, uu: plant_outputs_components(s, uu, p).velocity))(
        states, u))
    return (np.max(np.stack(list(parts.values())), 0), parts, np.asarray(est)[:-1],
            np.any(np.sign(vel[:-1]) != np.sign(vel[1:]), axis=1))


def _reversals_refined(p, controller, gains, carry0, inputs, sensors, plain, fine):
    """The closed loop of ``inputs`` from ``carry0`` (``rollout.loop_start``) at the ``plain``
    step, each tick over which a leg's velocity changes sign (Coulomb friction reverses)
    integrated again with ``fine``: (q (N, 3), refined (N,))."""
    from ups3s_jax import rollout as R
    from ups3s_jax.plant import plant_outputs_components

    def run():
        def tick(carry, inp):
            st, ctrl = carry
            rf, nd, na, _ = inp
            ctrl, uu = controller.step(ctrl, R._measure_components(p, st, rf.t, nd, na, sensors),
                                       rf, gains)
            uu = jnp.asarray(uu)
            new, _ = R.integrate_tick(p, st, uu, None, plain)
            v0 = plant_outputs_components(st, uu, p).velocity
            v1 = plant_outputs_components(new, uu, p).velocity
            need = jnp.any(jnp.sign(v0) != jnp.sign(v1))
            new = jax.lax.cond(need, lambda: R.integrate_tick(p, st, uu, None, fine)[0],
                               lambda: new)
            return (new, ctrl), (jnp.stack(st.q, -1), need)
        return jax.lax.scan(tick, carry0, inputs)[1]
    return tuple(np.asarray(x) for x in jax.jit(run)())


# samples of the 256 x 10 s sweeps checked by the reversal part: the verification's one real
# miss (228), the ill-conditioned PID sample 212, and two right ones (controls of the
# conditioning table); "nominal" rows: the nominal plant, prototype sensors, key 0
REVERSAL_SAMPLES = ("compound tuned:wider:228:unquantised", "pid hand-set:wider:212:unquantised",
                    "compound hand-set:standard:65:prototype",
                    "compound tuned:standard:28:prototype", "compound hand-set:nominal:0:prototype",
                    "pid hand-set:nominal:0:prototype")


def reversal_table(samples=REVERSAL_SAMPLES, n: int = 256, duration: float = 10.0) -> str:
    """Part 1f (``--parts reversal``): per sample, the default tick's true local error along its
    32-substep run (``_true_local_error``) at the ticks where a leg's velocity reverses and
    elsewhere, against the embedded estimate alone (``switch_estimate=False``, the diagnostic
    before 2026-12-24) and against the default's estimate with the friction switching estimate;
    and the default's mean z_c error with the reversal ticks integrated at 32 substeps
    (``_reversals_refined``)."""
    import ups3s_jax as ups
    from ups3s_jax import rollout as R
    from ups3s_jax.metrics import comprehensive_error
    from ups3s_jax.plant import initial_state
    from ups3s_jax.references import paper_motion
    from ups3s_jax.sensors import SensorConfig
    from ups3s_jax.simulation import control_times
    cfgs = configs()
    plain, fine, embedded = cfgs["plain"], cfgs["fine"], cfgs["noswitch"]
    rows = ["# The estimate at friction reversals (benchmarks/accuracy_study.py --parts reversal)",
            "", f"Samples of the {n} x {duration:g} s sweeps (gains:distribution:sample:sensors; "
            "nominal: the nominal plant, prototype sensors, key 0). true: the default tick's "
            "local error from each state of the 32-substep run against that run's next state, "
            "scaled as the diagnostic scales; embedded: the tick's embedded estimate alone "
            "(RolloutConfig(switch_estimate=False), the diagnostic before 2026-12-24); "
            "estimate: the default's (the larger of the embedded and the friction switching "
            "estimate, plant.friction_switch_error_components), both from the same states; "
            "reversal ticks: a leg's velocity changes sign over the tick. Default run: its "
            "largest estimate, embedded alone / with the switching estimate, whether it is "
            "flagged (resolved False) with and without, and rel: |mean z_c from 1 s - the "
            "32-substep run's| / it.", "",
            "| sample | E' (Pa) | reversal ticks | largest true: reversal / other | largest "
            "true / embedded: reversal / other | largest true / estimate: reversal / other "
            "(where true > 3e-4) | "
            "ticks true > 1e-3 (at a reversal; embedded <= 1e-3; estimate <= 1e-3) | default: "
            "largest embedded / estimate; flagged without / with; rel | reversal ticks at 32 "
            "substeps: rel |",
            "|---|---:|---:|---|---|---|---|---|---:|"]
    for spec in samples:
        gname, dist, i, sens = spec.split(":")
        if dist == "nominal":
            controller, gains = controller_and_gains(gname)
            from ups3s_jax.control import get_controller
            c = get_controller(controller)
            g = c.default_gains() if gains is None else jax.tree.map(jnp.asarray, gains)
            p = ups.default_params()
            refs = R.reference_samples(paper_motion(control_times(duration, 1e-3)), p)
            se, key = SensorConfig(), jax.random.PRNGKey(0)
        else:
            c, p, se, key, refs, g = sample_setup(gname, dist, int(i), n, duration, sens)
        t = np.asarray(refs.t)
        s0 = initial_state(refs.q[0], p)
        inputs = R.loop_inputs(refs, key, se, s0.q.dtype)
        carry0 = R.loop_start(p, c, g, s0, inputs, se)
        ticks = jax.jit(lambda cfg: R.loop_ticks(p, c, g, carry0, inputs, se, cfg)[1],
                        static_argnums=0)
        states, u, _ = ticks(fine)
        sp, _, (le, _) = ticks(plain)
        _, _, (le_emb, _) = ticks(embedded)
        true, _, emb, rev = _true_local_error(p, states, u, embedded)
        est = np.asarray(jax.jit(jax.vmap(
            lambda st, uu: R.integrate_tick(p, st, uu, None, plain)[1][0]))(states, u))[:-1]
        qh, need = _reversals_refined(p, c, g, carry0, inputs, se, plain, fine)

        def mz(q):
            z = np.asarray(comprehensive_error(jnp.asarray(q), refs.q))
            return float(z[t >= 1.0].mean())
        stack = lambda st: np.stack([np.asarray(x) for x in st.q], -1)  # noqa: E731
        zf = mz(stack(states))
        big = true > 1e-3
        r_emb, r_est = true / emb, true / est
        le, le_emb = np.asarray(le), np.asarray(le_emb)
        rows.append(
            f"| {spec} | {float(p.bulk_modulus):.2e} | {int(rev.sum())} | "
            f"{true[rev].max(initial=0):.1e} / {true[~rev].max():.1e} | "
            f"{r_emb[rev].max(initial=0):.0f} / {r_emb[~rev].max():.0f} | "
            f"{r_est[rev].max(initial=0):.2f} / {r_est[~rev].max():.2f} "
            f"({r_est[true > 3e-4].max(initial=0):.2f}) | {int(big.sum())} "
            f"({int((big & rev).sum())}; {int((big & (emb <= 1e-3)).sum())}; "
            f"{int((big & (est <= 1e-3)).sum())}) | "
            f"{float(np.max(le_emb)):.1e} / {float(np.max(le)):.1e}; "
            f"{bool(np.max(le_emb) > 1e-3)} / {bool(np.max(le) > 1e-3)}; "
            f"{abs(mz(stack(sp)) / zf - 1):.1e} | {abs(mz(qh) / zf - 1):.1e} |")
        print(rows[-1], flush=True)
    return "\n".join(rows) + "\n"


# the sweeps of the batch-refinement count (``--parts switch-batch``)
SWITCH_BATCH_SWEEPS = ("compound tuned:wider:unquantised", "compound hand-set:standard:prototype")


def switch_batch_table(n: int = 256, duration: float = 2.0, sweeps=SWITCH_BATCH_SWEEPS) -> str:
    """How often the batch takes the refinement branch under vmap (``integrate.batch_any``: at a
    tick where any sample's estimate exceeds the tolerance), with refinement on
    (``RolloutConfig(refine_substeps=16)``), with and without the friction switching estimate,
    and how often the switching estimate alone would flag a tick (refinement off)."""
    from ups3s_jax import rollout as R
    from ups3s_jax.plant import initial_state
    rows = [f"# The refinement branch under vmap, {n}-sample batches, {duration:g} s "
            "(benchmarks/accuracy_study.py --parts switch-batch)", "",
            "Per batch (one vmapped rollout loop of all samples of the sweep, the sweeps' plants, "
            "noise and gains), with RolloutConfig(refine_substeps=16): the ticks at which the "
            "batch takes the refinement branch (some sample's estimate over 1e-3), the samples "
            "with a refined tick, and the refined ticks summed over the samples; with the "
            "friction switching estimate (the default's estimate since 2026-12-24) and without "
            "(switch_estimate=False). Last column: refinement off, the ticks at which some "
            "sample's switching-inclusive estimate exceeds 1e-3 but no sample's embedded one "
            "does (the ticks the switching estimate adds to the branch). Wall: niced, on a "
            "shared machine, not a timing.", "",
            "| sweep | ticks | batch takes the branch: with / without the switching estimate | "
            "samples refined: with / without | refined ticks (sum): with / without | ticks "
            "added by the switching estimate (refinement off) | wall with / without (s) |",
            "|---|---:|---|---|---|---:|---|"]
    for sweep in sweeps:
        gname, dist, sens = sweep.split(":")
        c, pb, sb, keys, refs, g = batch_setup(gname, dist, n, duration, sens)

        def run(cfg):
            def one(p, se, key):
                s0 = initial_state(refs.q[0], p)
                inputs = R.loop_inputs(refs, key, se, s0.q.dtype)
                carry = R.loop_start(p, c, g, s0, inputs, se)
                return R.loop_ticks(p, c, g, carry, inputs, se, cfg)[1][2]
            t0 = time.perf_counter()
            err, refined = jax.jit(jax.vmap(one))(pb, sb, keys)
            return np.asarray(err), np.asarray(refined), time.perf_counter() - t0

        got = {}
        for label, cfg in (("with", R.RolloutConfig(refine_substeps=16)),
                           ("without", R.RolloutConfig(refine_substeps=16,
                                                       switch_estimate=False))):
            got[label] = run(cfg)
        e_on, _, _ = run(R.RolloutConfig())
        e_off, _, _ = run(R.RolloutConfig(switch_estimate=False))
        added = np.any(e_on > 1e-3, 0) & ~np.any(e_off > 1e-3, 0)
        ticks = e_on.shape[1]
        cell = lambda f: " / ".join(f(got[k][1]) for k in ("with", "without"))  # noqa: E731
        rows.append(
            f"| {sweep} | {ticks} | "
            + cell(lambda r: f"{int(np.any(r, 0).sum())} ({np.any(r, 0).mean():.1%})") + " | "
            + cell(lambda r: str(int(np.any(r, 1).sum()))) + " | "
            + cell(lambda r: str(int(r.sum()))) + f" | {int(added.sum())} | "
            + " / ".join(f"{got[k][2]:.0f}" for k in ("with", "without")) + " |")
        print(rows[-1], flush=True)
    return "\n".join(rows) + "\n"


# the drift part (part 2b): the runs it compares with the cached Radau closed loop
DRIFT_CONFIGS = ("plain", "s4", "s8", "fine", "s64")


def drift_table(out_dir: pathlib.Path, duration: float = 10.0, modulus: float = 1e8) -> str:
    """Part 2b (``--parts drift``): the closed loop of the Radau part (hand-set PID, paper motion,
    ideal sensors) at one modulus, against its cached Radau run: what the state deviation means
    for mean z_c (from 1 s; the 1 % rule: the default against the 16x finer step), when it
    develops and why. (a) mean z_c and the largest attitude deviation per second at 2, 4, 8, 32
    and 64 RK4 substeps; (b) the default tick's true local error (one default tick from each
    state of the 32-substep run, against that run's next state, scaled as the diagnostic scales)
    against its own estimate, at ticks where a leg's velocity changes sign (Coulomb friction
    reverses) and elsewhere; (c) the default with those ticks integrated at 32 substeps; (d)
    restarts: the default's state at T continued at 32 substeps, and the reverse; (e) the
    32-substep run from perturbed starts; (f) the time shift that best aligns the default's yaw
    with the reference's per second."""
    import ups3s_jax as ups
    from ups3s_jax import rollout as R
    from ups3s_jax.control import get_controller
    from ups3s_jax.integrate import RK4Embedded
    from ups3s_jax.metrics import comprehensive_error
    from ups3s_jax.plant import initial_state, plant_rhs_components
    from ups3s_jax.references import paper_motion
    from ups3s_jax.sensors import SensorConfig
    from ups3s_jax.simulation import control_times

    radau, _ = _radau_cached(out_dir / f"radau_closed_{modulus:.1e}_{duration:g}s.npz", None,
                             cached_only=True)
    head = [f"# Closed-loop drift against Radau: hand-set PID, E' = {modulus:.1e} Pa, "
            f"{duration:g} s (benchmarks/accuracy_study.py --parts drift)", ""]
    if radau is None:
        return "\n".join(head + ["Not run: no cached Radau closed loop (run --parts radau "
                                 f"--radau-duration {duration:g} first)."]) + "\n"
    p = ups.default_params().replace(bulk_modulus=jnp.asarray(modulus))
    pid = get_controller("pid")
    g = pid.default_gains()
    refs = R.reference_samples(paper_motion(control_times(duration, 1e-3)), p)
    s0 = initial_state(refs.q[0], p)
    sc = SensorConfig.ideal()
    t = np.asarray(refs.t)
    cfgs = dict(configs(), s4=R.RolloutConfig(substeps=4), s8=R.RolloutConfig(substeps=8),
                s64=R.RolloutConfig(substeps=64, solver=RK4Embedded()))
    plain, fine = cfgs["plain"], cfgs["fine"]
    seconds = range(int(np.ceil(duration)))

    def mean_zc(q):
        z = np.asarray(comprehensive_error(jnp.asarray(q), refs.q))
        return float(z[t >= 1.0].mean())

    def per_second(dev, tt=t):
        return " ".join(f"{dev[(tt >= k) & (tt < k + 1)].max():.1e}" if np.any(tt >= k) else "-"
                        for k in seconds)

    run = _run_closed_loop_jit()
    z_radau = mean_zc(radau.q)
    q = {}
    lines = head + [
        f"Mean z_c from 1 s: Radau {z_radau:.6e} rad. rel: |mean z_c - Radau's| / Radau's; "
        "vs 32: against the 32-substep run (the 1 % rule's 16x finer step). Deviations: "
        "max over the run of |q - Radau| per axis, and per second the largest over the axes.",
        "", "| substeps | mean z_c rel | vs 32 | estimate (resolved) | max dev roll / pitch / "
        "yaw (rad) | largest dev in second 0, 1, ... (rad) |", "|---|---:|---:|---|---|---|"]
    trs = {}
    for label in DRIFT_CONFIGS:
        trs[label] = run(p, pid, g, refs, s0, jax.random.PRNGKey(0), sc, cfgs[label])
        q[label] = np.asarray(trs[label].q)
    for label in DRIFT_CONFIGS:
        tr, dq = trs[label], np.abs(q[label] - radau.q)
        lines.append(f"| {cfgs[label].substeps} | {abs(mean_zc(q[label]) / z_radau - 1):.1e} | "
                     f"{abs(mean_zc(q[label]) / mean_zc(q['fine']) - 1):.1e} | "
                     f"{float(jnp.nanmax(tr.local_error)):.1e} ({bool(tr.resolved)}) | "
                     + " / ".join(f"{x:.1e}" for x in dq.max(0)) + f" | {per_second(dq.max(1))} |")
        print(lines[-1], flush=True)

    # (b) the default tick's true local error from the 32-substep run's states
    inputs = R.loop_inputs(refs, jax.random.PRNGKey(0), sc, s0.q.dtype)
    carry0 = R.loop_start(p, pid, g, s0, inputs, sc)
    sl = lambda a, b: jax.tree.map(lambda x: x[a:b], inputs)  # noqa: E731
    ticks = jax.jit(lambda c, inp, cfg: R.loop_ticks(p, pid, g, c, inp, sc, cfg),
                    static_argnums=(2,))
    _, (states, u, _) = ticks(carry0, inputs, fine)
    true, parts, est, rev = _true_local_error(p, states, u, plain)
    worst = int(np.argmax(true))
    # two other estimates of the same tick: the second-order embedded one (h/6)(k3 - k2) of each
    # substep, and step doubling (one RK4 step of the whole tick against the two substeps, / 15)
    scale_c = R.error_scale(jax.tree.map(lambda a: a[0], states), p)

    def other_estimates(s, uu):
        f = lambda y: plant_rhs_components(y, uu, p)  # noqa: E731
        ax = lambda y, k, h: jax.tree.map(lambda a, b: a + h * b, y, k)  # noqa: E731

        def rk4(y, h):
            k1 = f(y)
            k2 = f(ax(y, k1, h / 2))
            k3 = f(ax(y, k2, h / 2))
            k4 = f(ax(y, k3, h))
            e = R.scaled_error(jax.tree.map(lambda a, b: (h / 6) * (a - b), k3, k2), scale_c)
            return jax.tree.map(lambda y0, a, b, c, d: y0 + h / 6 * (a + 2 * b + 2 * c + d),
                                y, k1, k2, k3, k4), e
        half = plain.dt / plain.substeps
        y, e1 = rk4(s, half)
        y, e2 = rk4(y, half)
        big, _ = rk4(s, plain.dt)
        return (jnp.maximum(e1, e2),
                R.scaled_error(jax.tree.map(lambda a, b: (a - b) / 15.0, big, y), scale_c))
    est_k32, est_double = (np.asarray(x)[:-1] for x in jax.jit(jax.vmap(other_estimates))(
        states, u))
    lines += ["", "The default tick's true local error (scaled as the diagnostic scales: q 1 rad, "
              "omega 1 rad/s, pressures by the supply pressure, spool 1, spool rate 100 1/s) "
              "against its own estimate, from each state of the 32-substep run:", "",
              "| ticks | count | largest true | estimate | largest estimate | largest true / "
              "estimate | median true / estimate |", "|---|---:|---:|---|---:|---:|---:|"]
    for name, m in (("a leg velocity reverses", rev), ("no reversal", ~rev), ("all", rev | ~rev)):
        for ename, e in (("the rollout's, (h/6)(k4 - k5)", est), ("(h/6)(k3 - k2)", est_k32),
                         ("step doubling / 15", est_double)):
            r = true[m] / e[m]
            lines.append(f"| {name} | {int(m.sum())} | {true[m].max():.1e} | {ename} | "
                         f"{e[m].max():.1e} | {r.max():.0f} | {np.median(r):.2f} |")
    lines += ["", f"Largest true local error {true[worst]:.1e} at t = {t[worst]:.3f} s (its "
              f"estimate {est[worst]:.1e}), in "
              f"{max(parts, key=lambda f: parts[f][worst])}; per component the largest true: "
              + ", ".join(f"{f} {parts[f].max():.1e}" for f in parts) + "."]

    # (c) the default with the reversal ticks at 32 substeps
    qh, need = _reversals_refined(p, pid, g, carry0, inputs, sc, plain, fine)
    lines += ["", "| variant | mean z_c rel | largest dev per second vs 32 substeps (rad) |",
              "|---|---:|---|",
              f"| default | {abs(mean_zc(q['plain']) / z_radau - 1):.1e} | "
              f"{per_second(np.abs(q['plain'] - q['fine']).max(1))} |",
              f"| default, its {int(need.sum())} reversal ticks at 32 substeps | "
              f"{abs(mean_zc(qh) / z_radau - 1):.1e} | "
              f"{per_second(np.abs(qh - q['fine']).max(1))} |"]

    # (d) restarts
    n = len(t)
    for T in (1.0, 6.0):
        k = int(round(T / 1e-3))
        if k >= n:
            continue
        c_plain, _ = ticks(carry0, sl(0, k), plain)
        c_fine, _ = ticks(carry0, sl(0, k), fine)
        for name, c, first, cfg in (
                (f"default to {T:g} s, then 32 substeps", c_plain, "plain", fine),
                (f"32 substeps to {T:g} s, then the default", c_fine, "fine", plain)):
            _, (st, _, _) = ticks(c, sl(k, n), cfg)
            qq = np.concatenate([q[first][:k], np.stack([np.asarray(x) for x in st.q], -1)])
            lines.append(f"| {name} | {abs(mean_zc(qq) / z_radau - 1):.1e} | "
                         f"{per_second(np.abs(qq - q['fine']).max(1))} |")
    # (e) perturbed starts of the 32-substep run
    for name, s in (("32 substeps, start yaw +1e-7 rad", s0._replace(
                        q=s0.q + jnp.asarray([0.0, 0.0, 1e-7]))),
                    ("32 substeps, start yaw -1e-7 rad", s0._replace(
                        q=s0.q - jnp.asarray([0.0, 0.0, 1e-7]))),
                    ("32 substeps, start roll rate +1e-4 rad/s", s0._replace(
                        omega=s0.omega + jnp.asarray([1e-4, 0.0, 0.0])))):
        qq = np.asarray(run(p, pid, g, refs, s, jax.random.PRNGKey(0), sc, fine).q)
        lines.append(f"| {name} | {abs(mean_zc(qq) / z_radau - 1):.1e} | "
                     f"{per_second(np.abs(qq - q['fine']).max(1))} |")
    print("\n".join(lines[-6:]), flush=True)

    # (f) the default's yaw as a time-shifted copy of the reference's
    lines += ["", "Against the 32-substep run, per second: the deviation, the time shift of the "
              "32-substep run that best aligns it with the default (of yaw; of all six chamber "
              "pressures together), and the deviation left after that shift.", "",
              "| second | yaw dev (rad) | shift (ms) | left (rad) | pressure dev (Pa) | "
              "shift (ms) | left (Pa) |", "|---:|---:|---:|---:|---:|---:|---:|"]
    shifts = np.linspace(-1e-3, 1e-3, 2001)
    press = {c: np.concatenate([np.asarray(trs[c].pressure_a), np.asarray(trs[c].pressure_b)],
                               axis=1) for c in ("plain", "fine")}

    def aligned(a, b, m):
        left = [max(np.abs(a[m, i] - np.interp(t[m] + d, t, b[:, i])).max()
                    for i in range(a.shape[1])) for d in shifts]
        j = int(np.argmin(left))
        return f"{np.abs(a[m] - b[m]).max():.1e} | {shifts[j] * 1e3:+.3f} | {left[j]:.1e}"
    for k in seconds:
        m = (t >= k) & (t < k + 1)
        lines.append(f"| {k} | {aligned(q['plain'][:, 2:], q['fine'][:, 2:], m)} | "
                     f"{aligned(press['plain'], press['fine'], m)} |")
    yaw = np.asarray(radau.q)[:, 2] - np.asarray(refs.q)[:, 2]
    spool = np.abs(np.asarray(trs["fine"].spool_position))
    lines += ["", f"The loop itself (32 substeps): yaw error {yaw.min():+.2f} .. {yaw.max():+.2f} "
              f"rad about the reference; spool at or beyond its stop (|x_v| >= 1) on "
              f"{np.mean(np.any(spool >= 1.0, axis=1)):.0%} of the ticks; lowest chamber pressure "
              f"{min(np.min(trs['fine'].pressure_a), np.min(trs['fine'].pressure_b)) / 1e3:.1f} "
              "kPa."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="/tmp/accuracy_study")
    ap.add_argument("--n-samples", type=int, default=256)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--radau-duration", type=float, default=2.0)
    ap.add_argument("--parts", default="sweeps,radau",
                    help="comma list of sweeps, conditioning, sharper, tuner, robust-tol, radau, "
                    "drift, reversal, switch-batch")
    ap.add_argument("--configs", default="fine,plain,refined")
    ap.add_argument("--radau-configs", default="plain,rk4,etd,fine")
    ap.add_argument("--radau-moduli", default="1e8,2e8,7e8,1.4e9",
                    help="bulk moduli (Pa) of the Radau part, in the order they run (each "
                    "finished Radau run is cached, so a cheap-first order loses least when a "
                    "long run is cut off)")
    ap.add_argument("--sweeps", default=None, help="order of the sweeps, e.g. "
                    "compound_tuned:standard,pid_hand-set:wider (default: all)")
    ap.add_argument("--sharper-every", default="",
                    help="sweeps (as --sweeps) whose every sample the sharper part checks")
    ap.add_argument("--sharper-budget", type=float, default=None,
                    help="s: the sharper part starts no sample after this long")
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--sweeps-table", default="accuracy_sweeps.md",
                    help="file name (in benchmarks/results) of the sweeps' table; the "
                    "ensembles' goes to the same name with 'sweeps' replaced by 'ensemble'")
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out_dir)
    parts = a.parts.split(",")
    if "sweeps" in parts:
        if not a.table_only:
            run_sweeps(out, a.n_samples, a.duration, tuple(a.configs.split(",")),
                       sweep_order(a.sweeps))
        ens = ensemble_check(out, a.n_samples, a.duration, compute=not a.table_only)
        text = sweep_table(out, a.n_samples, a.duration, ens)
        (HERE / "results" / a.sweeps_table).write_text(text)
        (HERE / "results" / a.sweeps_table.replace("sweeps", "ensemble")).write_text(
            ensemble_table(ens))
        print(text, flush=True)
    if "sharper" in parts:
        sharp = sharper_check(out, a.n_samples, a.duration, compute=not a.table_only,
                              every=sweep_order(a.sharper_every) if a.sharper_every else (),
                              budget_s=a.sharper_budget)
        ens = ensemble_check(out, a.n_samples, a.duration, compute=not a.table_only,
                             extra=newly_unflagged_wrong(out, a.n_samples, a.duration, sharp))
        text = sharper_table(out, a.n_samples, a.duration, ens, sharp)
        (HERE / "results" / "accuracy_sharper.md").write_text(text)
        (HERE / "results" / "accuracy_ensemble.md").write_text(ensemble_table(ens))
        print(text, flush=True)
    if "tuner" in parts:
        text = tuner_check()
        (HERE / "results" / "accuracy_tuner.md").write_text(text)
        print(text, flush=True)
    if "robust-tol" in parts:
        text = robust_tolerance_count()
        (HERE / "results" / "accuracy_tuner_robust.md").write_text(text)
        print(text, flush=True)
    if "conditioning" in parts:
        text = conditioning_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_conditioning.md").write_text(text)
        print(text, flush=True)
    if "reversal" in parts:
        text = reversal_table(n=a.n_samples, duration=a.duration)
        (HERE / "results" / "accuracy_reversal.md").write_text(text)
        print(text, flush=True)
    if "twins" in parts:
        if not a.table_only:
            run_sweeps(out, a.n_samples, a.duration, ("twins",), sweep_order(a.sweeps))
        text = twins_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_twins.md").write_text(text)
        print(text, flush=True)
    if "flags" in parts:
        text = flags_table(out, a.n_samples, a.duration)
        (HERE / "results" / "accuracy_flags_switch.md").write_text(text)
        print(text, flush=True)
    if "switch-batch" in parts:
        text = switch_batch_table(n=a.n_samples, duration=a.duration)
        (HERE / "results" / "accuracy_switch_batch.md").write_text(text)
        print(text, flush=True)
    if "drift" in parts:
        modulus = float(a.radau_moduli.split(",")[0])
        text = drift_table(out, a.radau_duration, modulus)
        tag = f"{modulus:.2g}".replace("e+0", "e").replace("e+", "e")
        (HERE / "results" / f"accuracy_drift_{a.radau_duration:g}s_{tag}.md").write_text(text)
        print(text, flush=True)
    if "radau" in parts:
        text = radau_table(a.radau_duration, out, tuple(a.radau_configs.split(",")),
                           tuple(float(m) for m in a.radau_moduli.split(",")),
                           cached_only=a.table_only)
        name = ("accuracy_radau.md" if a.radau_duration == 2 else
                f"accuracy_radau_{a.radau_duration:g}s.md")
        (HERE / "results" / name).write_text(text)
        print(text, flush=True)


if __name__ == "__main__":
    main()
