"""Integrator choice for the rollout: RK4 step size against accuracy and stability.

1. Closed loop (PID, paper motion, ideal sensors) over the bulk-modulus range 2e8 .. 1.4e9 Pa:
   RK4 with 1, 2, 4, 8 substeps per 1 ms control period against 32 substeps.
2. Open loop (zero-mean valve sine sequence) against scipy Radau at rtol 1e-9: max attitude and
   pressure deviation over the horizon.

    python benchmarks/integrator_study.py [--duration 10] [--radau-duration 10] [--out FILE]

Prints a Markdown table and writes it to --out (default benchmarks/results/integrator.md).
"""

import argparse
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ups3s_jax as ups  # noqa: E402
from ups3s_jax.plant import initial_state  # noqa: E402
from ups3s_jax.rollout import RolloutConfig  # noqa: E402
from ups3s_jax.sensors import SensorConfig  # noqa: E402
from ups3s_jax.validation import open_loop_fixed_step, open_loop_radau, open_loop_test_input  # noqa: E402,E501


def closed_loop(duration, moduli, substeps_list, reference_substeps=32):
    rows = []
    for modulus in moduli:
        p = ups.default_params().replace(bulk_modulus=jnp.asarray(modulus))
        ref = ups.simulate(p, "pid", duration=duration, sensors=SensorConfig.ideal(),
                           config=RolloutConfig(substeps=reference_substeps))
        for n in substeps_list:
            t0 = time.perf_counter()
            tr = ups.simulate(p, "pid", duration=duration, sensors=SensorConfig.ideal(),
                              config=RolloutConfig(substeps=n))
            tr.q.block_until_ready()
            dq = float(jnp.max(jnp.abs(tr.q - ref.q)))
            dp = float(jnp.max(jnp.abs(jnp.concatenate([tr.pressure_a - ref.pressure_a,
                                                        tr.pressure_b - ref.pressure_b]))))
            rows.append((modulus, n, 1e-3 / n, bool(tr.diverged), dq, dp,
                         time.perf_counter() - t0))
    return rows


def open_loop(duration, substeps, modulus=7e8):
    p = ups.default_params().replace(bulk_modulus=jnp.asarray(modulus))
    state0 = initial_state(ups.home_attitude(p), p)
    n = int(round(duration / 1e-3))
    u = open_loop_test_input(jnp.arange(n) * 1e-3, state0.spool_position, amplitude=0.2)
    t0 = time.perf_counter()
    stiff = open_loop_radau(p, state0, u)
    t_radau = time.perf_counter() - t0
    out = []
    for s in substeps:
        fixed = jax.jit(open_loop_fixed_step, static_argnames=("substeps",))(p, state0, u,
                                                                             substeps=s)
        out.append((s, float(jnp.max(jnp.abs(fixed.q - stiff.q))),
                    float(jnp.max(jnp.abs(fixed.pressure_a - stiff.pressure_a))),
                    float(jnp.max(jnp.abs(fixed.pressure_b - stiff.pressure_b))),
                    float(jnp.max(jnp.abs(stiff.q - stiff.q[0])))))
    return out, t_radau


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--radau-duration", type=float, default=10.0)
    ap.add_argument("--radau-moduli", type=float, nargs="+", default=[2e8, 7e8, 1.4e9])
    ap.add_argument("--skip-closed-loop", action="store_true")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" /
                                         "integrator.md"))
    a = ap.parse_args()
    lines = [f"## Closed loop, PID, paper motion {a.duration:g} s, deviation from RK4 with 32 "
             "substeps", "",
             "| E' (Pa) | substeps | h (s) | diverged | max attitude dev (rad) | "
             "max pressure dev (Pa) | wall (s) |", "|---|---|---|---|---|---|---|"]
    for r in ([] if a.skip_closed_loop else
              closed_loop(a.duration, (2e8, 7e8, 1.4e9), (1, 2, 4, 8))):
        lines.append(f"| {r[0]:.1e} | {r[1]} | {r[2]:.2e} | {r[3]} | {r[4]:.2e} | {r[5]:.2e} | "
                     f"{r[6]:.2f} |")
    for modulus in a.radau_moduli:
        ol, t_radau = open_loop(a.radau_duration, (1, 2, 4, 8), modulus)
        lines += ["", f"## Open loop against scipy Radau (rtol 1e-9), {a.radau_duration:g} s, "
                  f"E' = {modulus:.1e} Pa (Radau took {t_radau:.0f} s)", "",
                  "| substeps | max attitude dev (rad) | max P_A dev (Pa) | max P_B dev (Pa) | "
                  "attitude excursion (rad) |", "|---|---|---|---|---|"]
        for r in ol:
            lines.append(f"| {r[0]} | {r[1]:.2e} | {r[2]:.2e} | {r[3]:.2e} | {r[4]:.3f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)


if __name__ == "__main__":
    main()
