"""Modes of a linearised system: natural frequency, damping ratio and a mode-shape label
(docs/analysis.md section 2), and the locked-valve hand calculation they are checked against.

For a continuous system the eigenvalues s of A are used directly; for a discrete (sampled-data)
system the z-plane poles are mapped by s = log(z) / T (principal branch: |Im s| <= pi / T). Then
natural frequency f_n = |s| / (2 pi) Hz and damping ratio zeta = -Re(s) / |s| (1 for a real
stable pole, < 0 unstable). A pole at z = 0 (|z| < 1e-9: a pure one-tick delay of a controller
state, e.g. the derivative filter's memory of the last sample) has no s; it is listed with
f_n = inf and label "controller".

Label, from participation factors (scale-free: p_k = |v_k w_k| / sum, v and w the right and
left eigenvectors, so a state's share does not depend on its unit): the states are grouped
into mechanical (attitude, angular velocity), hydraulic (chamber pressures), spool (position and
rate) and controller (its state). A mode with at least 30 % mechanical participation is labelled
by its largest attitude axis, "roll", "pitch" or "yaw" (a hydraulic-mechanical oscillation
shares its participation ~50/50 between the platform and the oil columns), or "roll/pitch" when
the roll and pitch parts are within a factor 2 of each other (roll and pitch have nearly equal
inertia and stiffness at home, so any combination of them is a mode); otherwise by its largest
group: "hydraulic", "spool" or "controller".
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..dynamics import mass_matrix
from ..hydraulics import chamber_volumes, effective_bulk_modulus
from ..kinematics import actuator_displacement, leg_jacobian
from ..params import Params, home_attitude, piston_areas
from .linearize import StateSpace

__all__ = ["Mode", "modes", "continuous_poles", "locked_valve_modes", "locked_leg_stiffness",
           "modes_table", "LABELS"]

LABELS = ("roll", "pitch", "yaw", "roll/pitch", "hydraulic", "spool", "controller")


class Mode(NamedTuple):
    """One mode (a real pole or a complex pair, listed once with Im s >= 0).

    s: complex eigenvalue (1/s), inf for a z = 0 pole; z: the z-plane pole (discrete) or None;
    frequency_hz: natural frequency |s| / 2 pi; damping: -Re s / |s|; label: see module
    docstring; shares: {group: fraction of the scaled eigenvector norm}.
    """

    s: complex
    z: complex | None
    frequency_hz: float
    damping: float
    label: str
    shares: dict


def continuous_poles(sys: StateSpace):
    """Poles in the s-plane (jnp, complex (n,)): eig(A), or log(eig(A)) / dt for a discrete
    system. Differentiable where the eigenvalues are distinct (``jnp.linalg.eigvals``)."""
    lam = jnp.linalg.eigvals(sys.A)
    if sys.discrete:
        return jnp.log(lam) / sys.dt
    return lam


def _group(name: str) -> str:
    if name in ("roll", "pitch", "yaw") or name.startswith("omega_"):
        return "mechanical"
    if name.startswith("P_"):
        return "hydraulic"
    if name.startswith("x_v") or name.startswith("xdot_v"):
        return "spool"
    return "controller"


def modes(sys: StateSpace, tol_zero: float = 1e-9) -> list[Mode]:
    """The modes of ``sys`` (numpy; not differentiable: see :func:`continuous_poles` for the
    differentiable poles), sorted by natural frequency; complex pairs listed once."""
    a = np.asarray(sys.A, dtype=float)
    lam, vec = np.linalg.eig(a)
    left = np.linalg.inv(vec)                 # rows: left eigenvectors
    out = []
    seen = np.zeros(len(lam), bool)
    groups = [_group(n) for n in sys.states]
    for i in np.argsort(np.abs(lam)):
        if seen[i]:
            continue
        seen[i] = True
        li = lam[i]
        if abs(li.imag) > 1e-12 * max(abs(li), 1.0):
            # mark its conjugate as seen (the closest unseen eigenvalue to conj(li))
            cand = np.where(~seen)[0]
            if cand.size:
                j = cand[np.argmin(np.abs(lam[cand] - np.conj(li)))]
                seen[j] = True
            if li.imag < 0:
                li = np.conj(li)
        if sys.discrete:
            z = complex(li)
            if abs(z) < tol_zero:
                s = complex(-np.inf, 0.0)
            else:
                s = complex(np.log(z) / sys.dt)
        else:
            z, s = None, complex(li)
        s_abs = abs(s)
        part = np.abs(vec[:, i] * left[i, :])
        part = part / (part.sum() or 1.0)
        shares = {}
        for g, v in zip(groups, part):
            shares[g] = shares.get(g, 0.0) + float(v)
        if not np.isfinite(s_abs):
            label, f_n, zeta = "controller", float("inf"), 1.0
        else:
            top = "mechanical" if shares.get("mechanical", 0.0) >= 0.3 else max(
                (g for g in shares if g != "mechanical"), key=shares.get)
            f_n = s_abs / (2 * np.pi)
            zeta = float(-s.real / s_abs) if s_abs > 0 else 1.0
            label = top
            if top == "mechanical":
                qi = [sys.states.index(n) for n in ("roll", "pitch", "yaw")]
                wi = [sys.states.index(n) for n in ("omega_x", "omega_y", "omega_z")]
                part_q = part[qi] + part[wi]
                order = np.argsort(-part_q)
                label = ("roll", "pitch", "yaw")[order[0]]
                if set(order[:2].tolist()) == {0, 1} and part_q[order[1]] > 0.5 * part_q[order[0]]:
                    label = "roll/pitch"
        out.append(Mode(s, z, float(f_n), float(zeta), label, shares))
    out.sort(key=lambda m: (m.frequency_hz, m.label))
    return out


def modes_table(mode_list, title: str = "") -> str:
    """A markdown table of modes (frequency, damping, label, s or z)."""
    lines = ([f"**{title}**", ""] if title else []) + [
        "| f_n (Hz) | damping ratio | label | s (1/s) |", "|---:|---:|---|---|"]
    for m in mode_list:
        f = "inf (z = 0)" if not np.isfinite(m.frequency_hz) else f"{m.frequency_hz:.4g}"
        s = "-" if not np.isfinite(abs(m.s)) else f"{m.s.real:.4g} {m.s.imag:+.4g}j"
        lines.append(f"| {f} | {m.damping:.3f} | {m.label} | {s} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# hand calculation


def locked_leg_stiffness(p: Params, q=None, pressure_a=None, pressure_b=None):
    """Axial stiffness of each leg with its valve locked shut (N/m, (3,)): the two trapped oil
    columns in parallel, k = E(P_A) A1^2 / V_A + E(P_B) A2^2 / V_B (Eq. 13 with the flows zero:
    dP_A = -E A1 dx1 / V_A, dP_B = +E A2 dx1 / V_B, dF = A1 dP_A - A2 dP_B). E(P) is the
    effective modulus at the chamber pressures (default: E' itself; with the entrained air of
    docs/model.md section 4 the mixture is 0.2-0.5 % softer at the ~4-6 MPa of the home trim,
    which :func:`locked_valve_modes` takes into account)."""
    q = home_attitude(p) if q is None else jnp.asarray(q)
    a1, a2 = piston_areas(p)
    va, vb = chamber_volumes(actuator_displacement(q, p), p)
    ea = p.bulk_modulus if pressure_a is None else effective_bulk_modulus(pressure_a, p)
    eb = p.bulk_modulus if pressure_b is None else effective_bulk_modulus(pressure_b, p)
    return ea * a1**2 / va + eb * a2**2 / vb


def locked_valve_modes(p: Params, q=None):
    """Hand calculation of the hydraulic-mechanical modes (docs/analysis.md section 2):
    generalised stiffness K = J^T diag(k) J (J the leg Jacobian, ldot = J omega), mass matrix H,
    undamped natural frequencies from K v = w^2 H v. Returns (frequencies Hz (3,) ascending,
    mode shapes (3, 3) columns in omega coordinates) as numpy arrays."""
    q = home_attitude(p) if q is None else jnp.asarray(q)
    from ..plant import initial_state
    trim = initial_state(q, p)        # the modulus at the static-equilibrium pressures
    k = np.asarray(locked_leg_stiffness(p, q, trim.pressure_a, trim.pressure_b))
    j = np.asarray(leg_jacobian(q, p))
    h = np.asarray(mass_matrix(q, p))
    chol = np.linalg.cholesky(h)                      # H = L L^T
    li = np.linalg.inv(chol)
    w2, y = np.linalg.eigh(li @ (j.T @ np.diag(k) @ j) @ li.T)
    return np.sqrt(w2) / (2 * np.pi), li.T @ y

