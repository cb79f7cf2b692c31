"""Command line: ``ups3s info | simulate | ...``.

Every subcommand runs in float64 (validation precision) unless it says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def cmd_info(args) -> int:
    _enable_x64()
    import jax.numpy as jnp

    import ups3s_jax as ups

    p = ups.validate_params(ups.default_params())
    print("ups3s", ups.__version__, "- parameters (SI units; see docs/model.md)")
    for f in dataclasses.fields(p):
        value = np.asarray(getattr(p, f.name))
        text = np.array2string(value, precision=6, separator=", ") if value.ndim else f"{value:.6g}"
        print(f"  {f.name:<28s} {text}")
    a1, a2 = ups.piston_areas(p)
    q_home = ups.home_attitude(p)
    forces = ups.inverse_dynamics(q_home, jnp.zeros(3), jnp.zeros(3), p)
    eig = np.linalg.eigvalsh(np.asarray(ups.mass_matrix(q_home, p)))
    print("derived")
    print(f"  piston areas A1, A2          {float(a1):.5e}, {float(a2):.5e} m^2")
    print(f"  home attitude                {np.asarray(q_home)} rad")
    print(f"  home leg length              {float(ups.home_leg_lengths(p)[0]):.6f} m "
          f"(L_min = {float(ups.min_leg_length(p)):.6f} m, mid-stroke)")
    print(f"  static leg forces at home    {np.array2string(np.asarray(forces), precision=4)} N "
          "(positive extends)")
    print(f"  eigenvalues of H at home     {np.array2string(eig, precision=4)} kg m^2")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ups3s", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the parameters, home leg length and static leg forces")
    return parser


COMMANDS = {"info": cmd_info}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return COMMANDS[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
