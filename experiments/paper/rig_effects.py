"""What the simulated plant lacks against the real rig, and what adding some of it does.

Runs PID and compound impedance control (hand-set gains) on the paper motion with one effect
changed at a time, and prints a Markdown table of mean and peak z_c (from 1 s), yaw peak and peak
leg force:

  ideal sensors | prototype sensors (default) | Coulomb friction x5 | slower valve (20 Hz spool)
  | softer oil (E' = 4e8 Pa) | payload x2 | valve flow gain -20 %

    python -m experiments.paper.rig_effects [--duration 10] [--out out/paper/rig_effects.md]
"""

from __future__ import annotations

import argparse
import pathlib

import jax

from ups3s_jax.io import atomic_write_text


def variants(p):
    import jax.numpy as jnp

    from ups3s_jax.sensors import SensorConfig

    return [
        ("ideal sensors", p, SensorConfig.ideal()),
        ("prototype sensors (default)", p, SensorConfig()),
        ("Coulomb friction x5 (750 N)", p.replace(coulomb_friction=5 * p.coulomb_friction),
         SensorConfig()),
        ("slower valve (20 Hz spool)", p.replace(spool_natural_frequency=jnp.asarray(20.0)),
         SensorConfig()),
        ("softer oil (E' = 4e8 Pa)", p.replace(bulk_modulus=jnp.asarray(4e8)), SensorConfig()),
        ("payload x2 (400 kg)", p.replace(platform_mass=2 * p.platform_mass), SensorConfig()),
        ("valve flow gain -20 %", p.replace(valve_flow_gain=0.8 * p.valve_flow_gain),
         SensorConfig()),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--out", default="out/paper/rig_effects.md")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import ups3s_jax as ups
    from ups3s_jax.metrics import error_summary

    p = ups.default_params()
    lines = [f"Paper motion, {a.duration:g} s, hand-set gains; z_c and yaw from 1 s on (rad).", "",
             "| variant | controller | mean z_c | peak z_c | yaw peak | peak leg force (N) |",
             "|---|---|---|---|---|---|"]
    for label, pv, sensors in variants(p):
        for name in ("pid", "compound"):
            traj = ups.simulate(pv, name, duration=a.duration, sensors=sensors)
            s = error_summary(traj, t_start=1.0)
            force = float(np.max(np.abs(np.asarray(traj.actuator_force)[1000:])))
            flag = " (diverged)" if bool(traj.diverged) else ""
            lines.append(f"| {label} | {name}{flag} | {float(s.zc_mean):.2e} | "
                         f"{float(s.zc_peak):.2e} | {float(s.err_peak[2]):.2e} | {force:.0f} |")
            print(lines[-1], flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
