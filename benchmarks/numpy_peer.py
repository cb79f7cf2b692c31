"""A NumPy/SciPy peer of the ups3s plant: the same model, written as a SciPy user would write it.

This module imports no JAX (``params_from_jax`` only reads attributes of a ``ups3s_jax.Params``
with ``np.asarray``). It is the "peer in the same run" of the performance issue: same physics,
same controller, same reference, same equilibrium start as ``ups3s_jax``, so that wall times of
the two can be compared on identical work, and so that the JAX model has an independently written
twin to be checked against (``tests/test_numpy_peer.py``).

Model (docs/model.md sections 0-8, ``docs/hydraulics_contract.md``)
  kinematics   R = Ry(q2) Rx(q1) Rz(q3), omega = W(q) qdot (omega in {N}), A_i = P + R a_i,
               d_i = A_i - B_i, l_i = |d_i|, s_i = d_i / l_i, ldot = J omega, J_i = (R a_i x s_i)^T
  dynamics     seven bodies (platform, 3 barrels, 3 rods), Kane's equations in omega coordinates:
               H(q) omegadot + c(q, omega) = J^T Q + tau_g(q) (+ external wrench)
  hydraulics   per the contract (regularised orifices, softplus-tanh bulk modulus, smooth end stops,
               second-order spool)
  state        y (18,) = [q (3), omega (3), P_A (3), P_B (3), x_v (3), x_v' (3)]
  controller   per-actuator PID on x1 with back-calculation anti-windup and the filtered derivative
               of ``ups3s_jax.sensors.derivative_filter_step``; ideal sensors
  reference    paper motion (model.md 8), r = l(q_ref) - L_min, rdot = J(q_ref) W(q_ref) qdot_ref
  start        rest in static equilibrium at q_ref(0) (own Newton solve, or a given y0)

Drivers (both return a dict of arrays sampled at the control rate, 1 kHz by default)
  simulate_solve_ivp   scipy.integrate.solve_ivp once per control interval, input held (ZOH)
  simulate_rk4         NumPy fixed-step classical RK4 loop

Units SI throughout (m, kg, s, N, Pa, rad); pressures absolute.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = [
    "FIELDS",
    "default_params",
    "params_from_jax",
    "prepare",
    "rotation_matrix",
    "angular_velocity_map",
    "leg_geometry",
    "leg_lengths",
    "leg_jacobian",
    "min_leg_length",
    "mass_matrix_and_forces",
    "inverse_dynamics",
    "hydraulic_rates",
    "actuator_force",
    "rhs",
    "paper_reference",
    "leg_reference",
    "equilibrium_pressures_and_spool",
    "equilibrium_state",
    "pid_init",
    "pid_step",
    "default_pid_gains",
    "default_atol",
    "simulate_solve_ivp",
    "simulate_rk4",
]

# ---------------------------------------------------------------------------------------------
# parameters

_DEFAULTS = dict(
    upper_radius=0.38,
    lower_radius=0.51,
    joint_height=1.15,
    joint_angles=(math.pi, math.pi / 3, -math.pi / 3),
    home_yaw=math.pi / 6,
    gravity=9.81,
    platform_mass=200.0,
    platform_com=(0.0, 0.0, 0.10),
    platform_inertia=(12.5, 12.5, 25.0),
    barrel_mass=8.0,
    barrel_com_offset=0.30,
    barrel_inertia_transverse=0.24,
    barrel_inertia_axial=0.01,
    rod_mass=3.0,
    rod_com_offset=0.30,
    rod_inertia_transverse=0.09,
    rod_inertia_axial=0.002,
    external_force=(0.0, 0.0, 0.0),
    external_torque=(0.0, 0.0, 0.0),
    bore_diameter=0.040,
    rod_diameter=0.025,
    stroke=0.45,
    supply_pressure=10.1e6,
    tank_pressure=0.1e6,
    oil_density=850.0,
    bulk_modulus=7.0e8,
    dead_volume_a=4.0e-5,
    dead_volume_b=4.0e-5,
    valve_flow_gain=(20e-3 / 60.0) / math.sqrt(3.5e6),
    spool_natural_frequency=60.0,
    spool_damping=0.7,
    laminar_pressure=2.0e5,
    spool_lap=1.0e-3,
    internal_leakage=0.0,
    viscous_friction=1500.0,
    coulomb_friction=150.0,
    coulomb_velocity=2.0e-3,
    end_stop_stiffness=1.0e7,
    end_stop_damping=2.0e4,
    end_stop_smoothing=1.0e-4,
    cavitation_pressure=2.0e3,
    air_fraction=1.0e-3,
    air_polytropic_index=1.0,
    atmospheric_pressure=1.01325e5,
)

#: names of the physical parameters (the fields of ``ups3s_jax.Params``)
FIELDS = tuple(_DEFAULTS)

_VECTORS = ("joint_angles", "platform_com", "platform_inertia", "external_force",
            "external_torque")


def _to_plain(name, value):
    if name in _VECTORS:
        return np.array(value, dtype=float).reshape(3)
    return float(np.asarray(value, dtype=float))


def default_params(**changes) -> dict:
    """The defaults (model.md 1) as a dict of floats and (3,) float arrays (same names as the fields
    of ``ups3s_jax.Params``); keyword arguments override entries."""
    d = {k: _to_plain(k, v) for k, v in _DEFAULTS.items()}
    for k, v in changes.items():
        if k not in d:
            raise TypeError(f"unknown parameter {k!r}")
        d[k] = _to_plain(k, v)
    return d


def params_from_jax(p) -> dict:
    """Convert a ``ups3s_jax.Params`` (or anything with the same attributes) to the plain dict of
    this module, by ``np.asarray`` on each attribute (scalar leaves -> float, vectors -> (3,))."""
    return {k: _to_plain(k, getattr(p, k)) for k in FIELDS}


def prepare(prm: dict) -> dict:
    """Add the derived constants (keys starting with ``_``) to a copy of ``prm``: piston areas,
    joint positions B (3 legs, 3) and a (3 legs, 3), L_min, spool natural frequency in rad/s.
    Every function below calls it when the derived keys are missing; drivers call it once."""
    if "_prepared" in prm:
        return prm
    d = dict(prm)
    eta = d["joint_angles"]
    d["_A1"] = math.pi * d["bore_diameter"] ** 2 / 4.0
    d["_A2"] = math.pi * (d["bore_diameter"] ** 2 - d["rod_diameter"] ** 2) / 4.0
    d["_B"] = np.stack([d["lower_radius"] * np.cos(eta), d["lower_radius"] * np.sin(eta),
                        np.zeros(3)], axis=1)
    d["_a"] = np.stack([d["upper_radius"] * np.cos(eta), d["upper_radius"] * np.sin(eta),
                        np.zeros(3)], axis=1)
    d["_P"] = np.array([0.0, 0.0, d["joint_height"]])
    d["_g"] = np.array([0.0, 0.0, -d["gravity"]])
    d["_wv"] = 2.0 * math.pi * d["spool_natural_frequency"]
    d["_prepared"] = True
    q_home = np.array([0.0, 0.0, d["home_yaw"]])
    # L_min = l_home - S/2 (leg 1 at home; the three are equal by symmetry), as ups3s_jax does
    d["_Lmin"] = leg_lengths(q_home, d) - d["stroke"] / 2.0   # per leg, (3,) m
    return d


# ---------------------------------------------------------------------------------------------
# kinematics (docs/model.md section 2)


_I1 = np.array([1, 2, 0])
_I2 = np.array([2, 0, 1])


def _cross(a, b):
    """Cross product of (..., 3) arrays (cheaper than np.cross for tiny arrays)."""
    return a[..., _I1] * b[..., _I2] - a[..., _I2] * b[..., _I1]


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _skew_batch(v):
    """[v_i]x for (n, 3) -> (n, 3, 3)."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def rotation_matrix(q):
    """R(q) = Ry(q2) Rx(q1) Rz(q3), maps {A} components to {N}."""
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    c3, s3 = math.cos(q[2]), math.sin(q[2])
    ry = np.array([[c2, 0.0, s2], [0.0, 1.0, 0.0], [-s2, 0.0, c2]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c1, -s1], [0.0, s1, c1]])
    rz = np.array([[c3, -s3, 0.0], [s3, c3, 0.0], [0.0, 0.0, 1.0]])
    return ry @ rx @ rz


def angular_velocity_map(q):
    """W(q): omega = W qdot, columns Ry(q2) e1, e2, Ry(q2) Rx(q1) e3."""
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    return np.array([[c2, 0.0, s2 * c1],
                     [0.0, 1.0, -s1],
                     [-s2, 0.0, c2 * c1]])


def leg_geometry(q, prm):
    """(R, R a_i (3, 3), d_i (3, 3), l (3,), s_i (3, 3)); leading axis = leg."""
    prm = prepare(prm)
    rot = rotation_matrix(q)
    arm = prm["_a"] @ rot.T
    d = prm["_P"] + arm - prm["_B"]
    length = np.sqrt(np.sum(d * d, axis=1))
    return rot, arm, d, length, d / length[:, None]


def leg_lengths(q, prm):
    """Leg lengths l(q), (3,) m."""
    return leg_geometry(q, prm)[3]


def leg_jacobian(q, prm):
    """J(q) (3, 3): ldot = J omega, row i = (R a_i x s_i)^T."""
    _, arm, _, _, s = leg_geometry(q, prm)
    return _cross(arm, s)


def min_leg_length(prm):
    """L_min = l_home - S/2, m."""
    return prepare(prm)["_Lmin"]


# ---------------------------------------------------------------------------------------------
# rigid-body dynamics (docs/model.md 3), Kane's method with closed-form partial velocities


def mass_matrix_and_forces(q, omega, prm, geometry=None, wrench=None):
    """H (3, 3), c (3,) and tau_g (3,) in omega coordinates, plus J (3, 3).

    H omegadot + c = J^T Q + tau_g. Bodies: the platform (mass at P + R r_c, central inertia
    R diag(I) R^T), and per leg the barrel (mass at B_i + d_b s_i) and rod (mass at A_i - d_r s_i),
    both turning with omega_L = s x sdot (no spin about s), transverse inertia only.
    tau_g includes gravity on all seven bodies and the constant external load of ``prm`` plus an
    optional ``wrench`` = (force (3,), torque (3,)) in {N}.
    """
    prm = prepare(prm)
    rot, arm, _, length, s = leg_geometry(q, prm) if geometry is None else geometry
    g = prm["_g"]
    w = np.asarray(omega, dtype=float)

    # platform
    mp = prm["platform_mass"]
    rc = rot @ prm["platform_com"]
    vc = -_skew(rc)                                       # v_com = vc @ omega
    ip = (rot * prm["platform_inertia"]) @ rot.T
    h = mp * vc.T @ vc + ip
    acc_c = _cross(w, _cross(w, rc))
    c = mp * vc.T @ acc_c + _cross(w, ip @ w)
    force = mp * g + prm["external_force"]
    torque = prm["external_torque"].copy()
    if wrench is not None:
        force = force + np.asarray(wrench[0], dtype=float)
        torque = torque + np.asarray(wrench[1], dtype=float)
    tau = vc.T @ force + torque

    # legs, batched over the leading leg axis: every (3, 3) map below acts on omega
    mb, mr = prm["barrel_mass"], prm["rod_mass"]
    db, dr = prm["barrel_com_offset"], prm["rod_com_offset"]
    it = prm["barrel_inertia_transverse"] + prm["rod_inertia_transverse"]
    lc = length[:, None]
    ll = length[:, None, None]
    va = -_skew_batch(arm)                                # v_A = va @ omega
    ss = s[:, :, None] * s[:, None, :]
    sd = (np.eye(3) - ss) @ va / ll                       # sdot = sd @ omega
    vb = db * sd                                          # barrel centre of mass
    vr = ss @ va + (ll - dr) * sd                         # rod centre of mass (A - d_r s)
    om = _skew_batch(s) @ sd                              # omega_L = s x sdot
    jac = _cross(arm, s)
    # velocity-product accelerations (omegadot = 0)
    v_a = _cross(w, arm)
    a_a = _cross(w, v_a)
    ldot = np.sum(s * v_a, axis=1)[:, None]
    sdot = (v_a - ldot * s) / lc
    lddot = np.sum(s * a_a, axis=1)[:, None] + lc * np.sum(sdot * sdot, axis=1)[:, None]
    sddot = (a_a - lddot * s - 2.0 * ldot * sdot) / lc
    acc_b = db * sddot
    acc_r = lddot * s + 2.0 * ldot * sdot + (lc - dr) * sddot
    alpha = _cross(s, sddot)
    # H += sum over the 6 leg parts of m V^T V (+ I_t Om^T Om), c += m V^T a (+ I_t Om^T alpha):
    # stack sqrt(mass)-weighted rows so that each is one matrix product
    sb, sr, si = math.sqrt(mb), math.sqrt(mr), math.sqrt(it)
    rows = np.concatenate([sb * vb.reshape(9, 3), sr * vr.reshape(9, 3), si * om.reshape(9, 3)])
    accs = np.concatenate([sb * acc_b.ravel(), sr * acc_r.ravel(), si * alpha.ravel()])
    h = h + rows.T @ rows
    c = c + rows.T @ accs
    tau = tau + (mb * vb.sum(axis=0) + mr * vr.sum(axis=0)).T @ g
    return h, c, tau, jac


def inverse_dynamics(q, omega, omegadot, prm, wrench=None):
    """Actuator forces Q (3,) N that produce omegadot: J^T Q = H omegadot + c - tau_g."""
    h, c, tau, jac = mass_matrix_and_forces(q, omega, prm, wrench=wrench)
    return np.linalg.solve(jac.T, h @ np.asarray(omegadot, dtype=float) + c - tau)


# ---------------------------------------------------------------------------------------------
# hydraulics (docs/hydraulics_contract.md)


def _pos(x, lap):
    return 0.5 * (x + np.sqrt(x * x + lap * lap))


def _root(dp, p_cr):
    """Regularised sqrt: dp / (dp^2 + p_cr^2)^(1/4)."""
    return dp / (dp * dp + p_cr * p_cr) ** 0.25


def _root_prime(dp, p_cr):
    s = dp * dp + p_cr * p_cr
    return (0.5 * dp * dp + p_cr * p_cr) / s ** 1.25


def _softplus(z):
    return np.logaddexp(0.0, z)


def _sigmoid(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def actuator_force(x1, x2, pa, pb, prm):
    """Q = A1 P_A - A2 P_B - F_f(x2) + F_stop(x1, x2), (3,) N, + extends."""
    prm = prepare(prm)
    friction = prm["viscous_friction"] * x2 + prm["coulomb_friction"] * np.tanh(
        x2 / prm["coulomb_velocity"])
    d, stroke = prm["end_stop_smoothing"], prm["stroke"]
    pen_low = d * _softplus(-x1 / d)
    pen_high = d * _softplus((x1 - stroke) / d)
    contact = _sigmoid(-x1 / d) + _sigmoid((x1 - stroke) / d)
    stop = prm["end_stop_stiffness"] * (pen_low - pen_high) - prm["end_stop_damping"] * contact * x2
    return prm["_A1"] * pa - prm["_A2"] * pb - friction + stop


def _bulk_modulus(pressure, prm):
    """Mixture (liquid + entrained air) bulk modulus of the contract, Pa."""
    pv = prm["cavitation_pressure"]
    gas = _pos(pressure - pv, pv)
    n = prm["air_polytropic_index"]
    theta = prm["air_fraction"] * np.exp(np.log(prm["atmospheric_pressure"] / gas) / n)
    return prm["bulk_modulus"] * n * gas * (1.0 + theta) / (n * gas + theta * prm["bulk_modulus"])


def hydraulic_rates(x1, x2, pa, pb, xv, prm):
    """(dP_A/dt, dP_B/dt), (3,) each, Pa/s, per the contract."""
    prm = prepare(prm)
    lap, p_cr, kq = prm["spool_lap"], prm["laminar_pressure"], prm["valve_flow_gain"]
    ps, p0 = prm["supply_pressure"], prm["tank_pressure"]
    o_plus, o_minus = _pos(xv, lap), _pos(-xv, lap)
    q_pa = kq * o_plus * _root(ps - pa, p_cr)
    q_at = kq * o_minus * _root(pa - p0, p_cr)
    q_pb = kq * o_minus * _root(ps - pb, p_cr)
    q_bt = kq * o_plus * _root(pb - p0, p_cr)
    q_l = prm["internal_leakage"] * (pa - pb)
    v_a = prm["dead_volume_a"] + prm["_A1"] * x1
    v_b = prm["dead_volume_b"] + prm["_A2"] * (prm["stroke"] - x1)
    e_a, e_b = _bulk_modulus(pa, prm), _bulk_modulus(pb, prm)
    dpa = e_a / v_a * (q_pa - q_at - q_l - prm["_A1"] * x2)
    dpb = e_b / v_b * (q_pb - q_bt + q_l + prm["_A2"] * x2)
    return dpa, dpb


# ---------------------------------------------------------------------------------------------
# the plant


def rhs(t, y, u, prm, wrench=None):
    """dy/dt of the full plant (18,), y = [q, omega, P_A, P_B, x_v, x_v'], u (3,) valve input
    (saturated to [-1, 1] by the valve). ``t`` is unused (autonomous; kept for solve_ivp)."""
    prm = prepare(prm)
    q, w = y[0:3], y[3:6]
    pa, pb, xv, xvd = y[6:9], y[9:12], y[12:15], y[15:18]
    geo = leg_geometry(q, prm)
    h, c, tau, jac = mass_matrix_and_forces(q, w, prm, geometry=geo, wrench=wrench)
    x1 = geo[3] - prm["_Lmin"]
    x2 = jac @ w
    force = actuator_force(x1, x2, pa, pb, prm)
    wdot = np.linalg.solve(h, jac.T @ force + tau - c)
    qdot = np.linalg.solve(angular_velocity_map(q), w)
    dpa, dpb = hydraulic_rates(x1, x2, pa, pb, xv, prm)
    wv = prm["_wv"]
    xvdd = wv * wv * (np.clip(u, -1.0, 1.0) - xv) - 2.0 * prm["spool_damping"] * wv * xvd
    return np.concatenate([qdot, wdot, dpa, dpb, xvd, xvdd])


def displacement(y, prm):
    """x1 = l(q) - L_min of a state y, (3,) m."""
    prm = prepare(prm)
    return leg_lengths(y[0:3], prm) - prm["_Lmin"]


# ---------------------------------------------------------------------------------------------
# reference (docs/model.md section 8)


def paper_reference(t, yaw=math.pi / 6):
    """Paper motion at times t (N,): (q_ref (N, 3), qdot_ref (N, 3)).
    roll = 0.1222 sin(0.1 2pi t) + 0.03487 sin(0.4 2pi t),
    pitch = 0.0873 sin(0.1 2pi t) + 0.05234 sin(0.25 2pi t), yaw constant."""
    t = np.asarray(t, dtype=float)
    w1, w2, w3 = 2 * math.pi * 0.1, 2 * math.pi * 0.4, 2 * math.pi * 0.25
    q = np.stack([0.1222 * np.sin(w1 * t) + 0.03487 * np.sin(w2 * t),
                  0.0873 * np.sin(w1 * t) + 0.05234 * np.sin(w3 * t),
                  np.full_like(t, yaw)], axis=1)
    qdot = np.stack([0.1222 * w1 * np.cos(w1 * t) + 0.03487 * w2 * np.cos(w2 * t),
                     0.0873 * w1 * np.cos(w1 * t) + 0.05234 * w3 * np.cos(w3 * t),
                     np.zeros_like(t)], axis=1)
    return q, qdot


def leg_reference(q_ref, qdot_ref, prm):
    """r = l(q_ref) - L_min and rdot = J(q_ref) W(q_ref) qdot_ref, (N, 3) m and m/s."""
    prm = prepare(prm)
    r = np.empty_like(q_ref)
    rdot = np.empty_like(q_ref)
    for k in range(q_ref.shape[0]):
        r[k] = leg_lengths(q_ref[k], prm) - prm["_Lmin"]
        rdot[k] = leg_jacobian(q_ref[k], prm) @ (angular_velocity_map(q_ref[k]) @ qdot_ref[k])
    return r, rdot


# ---------------------------------------------------------------------------------------------
# equilibrium start


def equilibrium_pressures_and_spool(static_force, prm, iterations=20, tol=1e-13):
    """Per actuator (x2 = 0): the spool x_v and pressures (P_A, P_B) with zero net flow into both
    chambers and A1 P_A - A2 P_B = static_force. Unknowns (t, P_A, P_B) with the land openings
    (lap/2) e^t and (lap/2) e^-t (x_v = lap sinh t). Start from the leakage-free closed form
    P_A + P_B = Ps + P0; Newton with the analytic 3x3 Jacobian (exact start without leakage)."""
    prm = prepare(prm)
    a1, a2 = prm["_A1"], prm["_A2"]
    ps, p0, p_cr = prm["supply_pressure"], prm["tank_pressure"], prm["laminar_pressure"]
    hl = 0.5 * prm["spool_lap"]
    lam = prm["internal_leakage"] / prm["valve_flow_gain"]
    g, gp = _root, _root_prime
    out = np.empty((3, np.size(static_force)))
    for i, f in enumerate(np.atleast_1d(np.asarray(static_force, dtype=float))):
        pa = (f + a2 * (ps + p0)) / (a1 + a2)
        pb = ps + p0 - pa
        t = 0.5 * (math.log(g(pa - p0, p_cr)) - math.log(g(ps - pa, p_cr)))
        x = np.array([t, pa, pb])
        for _ in range(iterations):
            t, pa, pb = x
            ep, em = math.exp(t), math.exp(-t)
            res = np.array([hl * (ep * g(ps - pa, p_cr) - em * g(pa - p0, p_cr)) - lam * (pa - pb),
                            hl * (em * g(ps - pb, p_cr) - ep * g(pb - p0, p_cr)) + lam * (pa - pb),
                            (a1 * pa - a2 * pb - f) / a1])
            jac = np.array([
                [hl * (ep * g(ps - pa, p_cr) + em * g(pa - p0, p_cr)),
                 -hl * (ep * gp(ps - pa, p_cr) + em * gp(pa - p0, p_cr)) - lam, lam],
                [-hl * (em * g(ps - pb, p_cr) + ep * g(pb - p0, p_cr)), lam,
                 -hl * (em * gp(ps - pb, p_cr) + ep * gp(pb - p0, p_cr)) - lam],
                [0.0, 1.0, -a2 / a1]])
            step = np.linalg.solve(jac, res)
            x = x - step
            if abs(step[0]) < tol and abs(step[1]) < tol * ps and abs(step[2]) < tol * ps:
                break
        out[:, i] = [prm["spool_lap"] * math.sinh(x[0]), x[1], x[2]]
    return out[0], out[1], out[2]


def equilibrium_state(q0, prm):
    """The plant at rest at q0 in static equilibrium: y0 (18,), spool at its hold-still offset."""
    prm = prepare(prm)
    q0 = np.asarray(q0, dtype=float)
    force = inverse_dynamics(q0, np.zeros(3), np.zeros(3), prm)
    xv, pa, pb = equilibrium_pressures_and_spool(force, prm)
    return np.concatenate([q0, np.zeros(3), pa, pb, xv, np.zeros(3)])


# ---------------------------------------------------------------------------------------------
# PID (ups3s_jax/control/pid.py, ups3s_jax/sensors.derivative_filter_step)


def default_pid_gains():
    """Hand-set gains of ups3s_jax.control.pid (``HAND_SET_GAINS``): kp 30 1/m, ki 400 1/(m s),
    kd 0 s/m. (kp = 60 drives the soft yaw mode into a ~10 Hz limit cycle, see pid.py.)"""
    return {"kp": 30.0, "ki": 400.0, "kd": 0.0}


def _gains(gains):
    if gains is None:
        gains = default_pid_gains()
    if isinstance(gains, dict):
        return (np.asarray(gains["kp"], float), np.asarray(gains["ki"], float),
                np.asarray(gains["kd"], float))
    kp, ki, kd = gains                         # a tuple / PIDGains-like (kp, ki, kd)
    return np.asarray(kp, float), np.asarray(ki, float), np.asarray(kd, float)


def pid_init(x1_measured):
    """Controller state: integral z = 0, derivative filter (x_prev = first measurement, v = 0)."""
    x = np.asarray(x1_measured, dtype=float).copy()
    return {"integral": np.zeros_like(x), "x_prev": x, "velocity": np.zeros_like(x)}


def pid_step(state, x1_measured, r, rdot, gains, dt=1e-3, cutoff_hz=50.0, antiwindup_time=0.05):
    """One PID sample: returns (new state, u (3,)).
    v = a v_prev + (1 - a)(x - x_prev)/dt, a = exp(-2 pi f_c dt);  e = r - x;
    u_raw = kp e + z + kd (rdot - v);  u = clip(u_raw, -1, 1);  z += dt (ki e + (u - u_raw)/T_t)."""
    kp, ki, kd = _gains(gains)
    x = np.asarray(x1_measured, dtype=float)
    a = math.exp(-2.0 * math.pi * cutoff_hz * dt)
    v = a * state["velocity"] + (1.0 - a) * (x - state["x_prev"]) / dt
    e = r - x
    u_raw = kp * e + state["integral"] + kd * (rdot - v)
    u = np.clip(u_raw, -1.0, 1.0)
    z = state["integral"] + dt * (ki * e + (u - u_raw) / antiwindup_time)
    return {"integral": z, "x_prev": x, "velocity": v}, u


# ---------------------------------------------------------------------------------------------
# drivers


def default_atol(rtol=1e-6):
    """Absolute tolerances per state component for solve_ivp: rtol x a typical magnitude
    (q, omega 1e-3 rad(/s), pressures 1e5 Pa, spool 1e-3, spool rate 1e-1 1/s)."""
    scale = np.concatenate([np.full(3, 1e-3), np.full(3, 1e-3), np.full(6, 1e5),
                            np.full(3, 1e-3), np.full(3, 1e-1)])
    return rtol * scale


def _setup(prm, duration, dt, y0):
    prm = prepare(prm)
    n = int(round(duration / dt))
    if n < 1:
        raise ValueError(f"duration = {duration!r} s is shorter than one control period {dt} s")
    t = np.arange(n) * dt
    q_ref, qdot_ref = paper_reference(t, prm["home_yaw"])
    r, rdot = leg_reference(q_ref, qdot_ref, prm)
    y = equilibrium_state(q_ref[0], prm) if y0 is None else np.array(y0, dtype=float)
    return prm, n, t, q_ref, r, rdot, y


def _closed_loop(prm, duration, gains, dt, y0, advance, cutoff_hz, antiwindup_time):
    prm, n, t, q_ref, r, rdot, y = _setup(prm, duration, dt, y0)
    states = np.empty((n, 18))
    disp = np.empty((n, 3))
    u_log = np.empty((n, 3))
    ctrl = pid_init(displacement(y, prm))
    stats = {"nfev": 0}
    start = time.perf_counter()
    for k in range(n):
        x1 = displacement(y, prm)                     # ideal sensor
        ctrl, u = pid_step(ctrl, x1, r[k], rdot[k], gains, dt, cutoff_hz, antiwindup_time)
        states[k], disp[k], u_log[k] = y, x1, u
        y = advance(t[k], y, u, stats)
    wall = time.perf_counter() - start
    return {"t": t, "q": states[:, 0:3], "omega": states[:, 3:6],
            "pressure_a": states[:, 6:9], "pressure_b": states[:, 9:12],
            "spool_position": states[:, 12:15], "valve_input": u_log, "displacement": disp,
            "q_ref": q_ref, "displacement_ref": r, "state": states, "final_state": y,
            "nfev": stats["nfev"], "wall_time": wall}


def simulate_solve_ivp(prm, duration, gains=None, y0=None, method="LSODA", rtol=1e-6, atol=None,
                       dt=1e-3, cutoff_hz=50.0, antiwindup_time=0.05, **solver_options):
    """Closed-loop PID on the paper motion, the plant integrated by ``scipy.integrate.solve_ivp``
    over each control interval [t_k, t_k + dt] with u_k held (one call per interval).

    Args: prm plain dict (``default_params`` / ``params_from_jax``); duration s; gains dict
    (kp, ki, kd) or None (hand-set); y0 (18,) start (default: own equilibrium at q_ref(0));
    method, rtol, atol (default ``default_atol(rtol)``) and extra options for solve_ivp.
    Returns a dict of arrays at the control rate: t (N,), q, pressure_a, pressure_b,
    valve_input, displacement (N, 3), plus omega, spool_position, q_ref, displacement_ref,
    state (N, 18), final_state, nfev and wall_time (s, of the loop).
    """
    from scipy.integrate import solve_ivp

    atol = default_atol(rtol) if atol is None else atol

    def advance(tk, y, u, stats):
        sol = solve_ivp(rhs, (tk, tk + dt), y, method=method, rtol=rtol, atol=atol, args=(u, prm),
                        **solver_options)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at t = {tk:.4f} s: {sol.message}")
        stats["nfev"] += sol.nfev
        return sol.y[:, -1]

    prm = prepare(prm)
    return _closed_loop(prm, duration, gains, dt, y0, advance, cutoff_hz, antiwindup_time)


def simulate_rk4(prm, duration, gains=None, dt_plant=1e-4, y0=None, dt=1e-3, cutoff_hz=50.0,
                 antiwindup_time=0.05):
    """Closed-loop PID on the paper motion with a NumPy fixed-step classical RK4 plant integrator
    (round(dt / dt_plant) steps per control interval, u held). Same arguments and return value
    as :func:`simulate_solve_ivp`."""
    substeps = max(1, int(round(dt / dt_plant)))
    h = dt / substeps

    def advance(tk, y, u, stats):
        for _ in range(substeps):
            k1 = rhs(0.0, y, u, prm)
            k2 = rhs(0.0, y + 0.5 * h * k1, u, prm)
            k3 = rhs(0.0, y + 0.5 * h * k2, u, prm)
            k4 = rhs(0.0, y + h * k3, u, prm)
            y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        stats["nfev"] += 4 * substeps
        return y

    prm = prepare(prm)
    return _closed_loop(prm, duration, gains, dt, y0, advance, cutoff_hz, antiwindup_time)


# ---------------------------------------------------------------------------------------------
# timing (python benchmarks/numpy_peer.py [duration])


def _main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description="Wall time of the NumPy/SciPy peer (PID, paper "
                                             "motion, default parameters)")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--jax-substeps", type=int, default=2,
                    help="RK4 substeps per 1 ms of the JAX rollout (its plant step dt/substeps)")
    args = ap.parse_args(argv)
    prm = prepare(default_params())
    y = equilibrium_state(np.array([0.0, 0.0, prm["home_yaw"]]), prm)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(2000):
        rhs(0.0, y, np.zeros(3), prm)
    per_call = (time.perf_counter() - t0) / 2000
    per_call_cpu = (time.process_time() - c0) / 2000
    print(f"rhs: {per_call * 1e6:.1f} us per call wall ({per_call_cpu * 1e6:.1f} us CPU)")
    runs = [("solve_ivp LSODA rtol 1e-6", lambda: simulate_solve_ivp(prm, args.duration)),
            ("NumPy RK4 h = 1e-4 s", lambda: simulate_rk4(prm, args.duration, dt_plant=1e-4)),
            (f"NumPy RK4 h = {1e-3 / args.jax_substeps:g} s (JAX step)",
             lambda: simulate_rk4(prm, args.duration, dt_plant=1e-3 / args.jax_substeps))]
    for name, fn in runs:
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(f"{name}: {wall:.2f} s wall ({cpu:.2f} s CPU) for {args.duration:g} s simulated "
              f"({out['nfev']} rhs calls), q(end) = {out['q'][-1]}")


if __name__ == "__main__":
    _main()
