"""Hydraulic actuators: valve, chambers, friction, end stops (model.md 4; Eq. 10-18).

The formulas are those of ``docs/hydraulics_contract.md`` (binding; the NumPy peer implements the
same). Per actuator, SI units, absolute pressures:

  x1  displacement (m, 0 .. S)        x2  extension velocity (m/s)
  P_A cap-side (chamber A) pressure   P_B rod-side (chamber B) pressure (Pa)
  x_v spool position (dimensionless, valve input units, S_m = 1)

Every function is pure and elementwise over the actuators: inputs of shape (3,) (or anything that
broadcasts against each other and against the parameter leaves) give outputs of that shape. They
work under ``jit``, ``vmap`` and ``grad`` and in float32 or float64 (the result dtype follows the
usual promotion of the inputs and the ``Params`` leaves).

Regularisation (model.md 4): the orifice law ``K_Q max(x_v, 0) sqrt(|dp|) sign(dp)`` of Eq. (10)
has a kink in x_v and an infinite slope at dp = 0. The contract replaces it by

  * smooth positive part  ``pos(x) = (x + sqrt(x^2 + lap^2)) / 2`` (each land open lap/2 at x_v = 0,
    a small centre leakage), and
  * the Simscape-form orifice ``q = K_Q o dp / (dp^2 + p_cr^2)^(1/4)``: laminar (linear) for
    |dp| << p_cr, turbulent (``K_Q o sqrt|dp|``) for |dp| >> p_cr, odd in dp, C-infinity.

No ``jnp.where`` branches are used in the model itself, so values and gradients are finite
everywhere, including x_v = 0, dp = 0, x2 = 0.

Physical pressures: the bulk modulus of the oil with its entrained air
(:func:`effective_bulk_modulus`, a liquid-gas mixture law) follows the gas law near the vapour /
air-release pressure and vanishes there, so a cavitating chamber approaches that floor without
crossing it and without a clamp, and recovers as soon as oil flows in.

The reduced (singular-perturbation, Eq. 16-18) model :func:`quasi_static_pressures` solves the
same regularised flow balance with dP/dt = 0, so the full model converges to it as E' grows.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .params import Params, piston_areas

__all__ = [
    "smooth_positive",
    "orifice_flow",
    "orifice_flow_inverse",
    "valve_openings",
    "valve_flows",
    "leakage_flow",
    "chamber_volumes",
    "effective_bulk_modulus",
    "pressure_rates",
    "friction_force",
    "coulomb_quadrature_error",
    "end_stop_force",
    "actuator_force",
    "saturate_valve_input",
    "spool_acceleration",
    "equilibrium_pressures_and_spool",
    "quasi_static_pressures",
    "reduced_actuator_force",
    "turbulent_quasi_static_pressures",
]


# ---------------------------------------------------------------------------------------------
# Valve (Eq. 10-11)


def smooth_positive(x, width):
    """Smooth positive part ``(x + sqrt(x^2 + width^2)) / 2`` (C-infinity, > 0 everywhere).

    Equals max(x, 0) up to ``width^2 / (4 |x|)`` for |x| >> width and ``width / 2`` at x = 0.
    It satisfies ``smooth_positive(x, w) * smooth_positive(-x, w) = w^2 / 4`` exactly.
    Shapes broadcast; units of ``x`` and ``width`` must agree.
    """
    x = jnp.asarray(x)
    return 0.5 * (x + jnp.sqrt(x * x + width * width))


def _g(dp, p_cr):
    """Regularised square root ``dp / (dp^2 + p_cr^2)^(1/4)`` (sqrt(Pa)): odd, increasing.
    Written with hypot so that no intermediate overflows in float32."""
    return dp / jnp.sqrt(jnp.hypot(dp, p_cr))


def _g_prime(dp, p_cr):
    """d _g / d dp = (dp^2 / 2 + p_cr^2) / (dp^2 + p_cr^2)^(5/4) > 0 (1/sqrt(Pa))."""
    t = jnp.hypot(dp, p_cr)
    r = dp / t
    return (1.0 - 0.5 * r * r) / jnp.sqrt(t)


def _g_inverse(s, p_cr):
    """Inverse of :func:`_g`: the pressure drop (Pa) whose regularised root is ``s`` (sqrt(Pa)).

    From ``g^4 (dp^2 + p_cr^2) = dp^4``: ``dp = s sqrt((s^2 + sqrt(s^4 + 4 p_cr^2)) / 2)``; smooth,
    odd, no branch (the inner square roots have arguments >= p_cr > 0)."""
    s2 = s * s
    return s * jnp.sqrt(0.5 * (s2 + jnp.hypot(s2, 2.0 * p_cr)))  # hypot: no overflow of s^4


def orifice_flow(opening, pressure_drop, p: Params):
    """Flow through one valve land (m^3/s), regularised Eq. (10):
    ``K_Q o dp / (dp^2 + p_cr^2)^(1/4)``.

    Args:
      opening: land opening o >= 0 (dimensionless, valve input units), any shape.
      pressure_drop: dp (Pa) from the upstream to the downstream port, any shape.
      p: parameters (``valve_flow_gain`` K_Q, ``laminar_pressure`` p_cr).
    Returns ``K_Q o sqrt|dp| sign(dp)`` for |dp| >> p_cr (turbulent), ``K_Q o dp / sqrt(p_cr)``
    for |dp| << p_cr (laminar); odd in dp, smooth, passive (``flow * dp >= 0`` for o >= 0).
    """
    return p.valve_flow_gain * opening * _g(jnp.asarray(pressure_drop), p.laminar_pressure)


def orifice_flow_inverse(opening, flow, p: Params):
    """Pressure drop (Pa) that drives ``flow`` (m^3/s) through a land of opening ``opening`` > 0
    under :func:`orifice_flow` (exact inverse, closed form)."""
    return _g_inverse(flow / (p.valve_flow_gain * opening), p.laminar_pressure)


def valve_openings(spool_position, p: Params):
    """(o_plus, o_minus) = (pos(x_v), pos(-x_v)), lap = ``spool_lap``: openings of the lands
    P->A, B->T (o_plus, open for x_v > 0) and P->B, A->T (o_minus, open for x_v < 0)."""
    return (smooth_positive(spool_position, p.spool_lap),
            smooth_positive(-jnp.asarray(spool_position), p.spool_lap))


def valve_flows(spool_position, pressure_a, pressure_b, p: Params):
    """Net valve flows into the chambers (m^3/s), Eq. (10-11) regularised:
    ``(Q_PA - Q_AT, Q_PB - Q_BT)``; leakage and piston flow not included.

    Args: spool_position x_v (-), pressure_a P_A (Pa), pressure_b P_B (Pa); shapes broadcast
    (normally (3,)).
    """
    o_p, o_m = valve_openings(spool_position, p)
    ps, p0 = p.supply_pressure, p.tank_pressure
    q_pa = orifice_flow(o_p, ps - pressure_a, p)
    q_at = orifice_flow(o_m, pressure_a - p0, p)
    q_pb = orifice_flow(o_m, ps - pressure_b, p)
    q_bt = orifice_flow(o_p, pressure_b - p0, p)
    return q_pa - q_at, q_pb - q_bt


def leakage_flow(pressure_a, pressure_b, p: Params):
    """Internal (cross-piston) leakage A -> B, ``C_L (P_A - P_B)`` (m^3/s); 0 by default."""
    return p.internal_leakage * (pressure_a - pressure_b)


# ---------------------------------------------------------------------------------------------
# Chambers (Eq. 13)


def chamber_volumes(displacement, p: Params):
    """(V_A, V_B) in m^3: ``V_A = V_A0 + A1 x1``, ``V_B = V_B0 + A2 (S - x1)`` (Eq. 13).

    ``displacement`` x1 in m, any shape. Not clamped (contract formula): the volumes stay positive
    for -V_A0/A1 < x1 < S + V_B0/A2 (-32 mm .. S + 52 mm with the defaults), far beyond the ~1 mm
    that the end stops let the piston penetrate at full force.
    """
    a1, a2 = piston_areas(p)
    x1 = jnp.asarray(displacement)
    return p.dead_volume_a + a1 * x1, p.dead_volume_b + a2 * (p.stroke - x1)


def effective_bulk_modulus(pressure, p: Params):
    """Bulk modulus of oil with entrained air (Pa), the liquid-gas mixture law
    (docs/model.md section 4):

      E(P) = E' (1 + theta) / (1 + theta E' / (n P_g)),   theta = alpha (p_atm / P_g)^(1/n),

    E' = ``bulk_modulus`` (the liquid), alpha = ``air_fraction`` (air per liquid volume at
    p_atm = ``atmospheric_pressure``), n = ``air_polytropic_index``, theta the air volume per
    liquid volume at the pressure P (polytropic compression), and P_g = pos(P - p_v, p_v) the
    pressure above the vapour / air-release pressure p_v = ``cavitation_pressure`` (smooth
    positive part, :func:`smooth_positive`; P_g = P - p_v to 1 % once P > 6 p_v).

    This is E = -V dP/dV of liquid (modulus E') holding air that follows P_g V^n = const.
    High pressure: E -> E' (theta -> 0; 0.5 % softer at the nominal 3.9 MPa with alpha = 1e-3).
    Near p_v the air dominates: E ~ n P_g (1 + theta) / theta ~ n P_g^2 / (alpha p_atm) (n = 1)
    -> 0, so a chamber expanded with its valve closed approaches p_v ever more slowly and does
    not cross it; below p_v (only an integrator's overshoot gets there) E stays positive and small
    (P_g ~ p_v^2 / (4 (p_v - P))), so oil flowing in brings the chamber back. alpha = 0 is the
    pure liquid, E = E' at every pressure (no floor). One log, one exp, two divisions; shapes
    broadcast.
    """
    gas = smooth_positive(jnp.asarray(pressure) - p.cavitation_pressure, p.cavitation_pressure)
    n = p.air_polytropic_index
    theta = p.air_fraction * jnp.exp(jnp.log(p.atmospheric_pressure / gas) / n)
    ng = n * gas
    return p.bulk_modulus * ng * (1.0 + theta) / (ng + theta * p.bulk_modulus)


def pressure_rates(displacement, velocity, pressure_a, pressure_b, spool_position, p: Params):
    """Chamber pressure rates (Pa/s), Eq. (13) with the contract's regularisations:

      dP_A/dt = E(P_A)/V_A (Q_PA - Q_AT - Q_L - A1 x2)
      dP_B/dt = E(P_B)/V_B (Q_PB - Q_BT + Q_L + A2 x2)

    Args: displacement x1 (m), velocity x2 (m/s), pressure_a / pressure_b (Pa), spool_position x_v
    (-); shapes broadcast (normally (3,)). Returns (dP_A/dt, dP_B/dt).
    """
    a1, a2 = piston_areas(p)
    v_a, v_b = chamber_volumes(displacement, p)
    q_a, q_b = valve_flows(spool_position, pressure_a, pressure_b, p)
    q_l = leakage_flow(pressure_a, pressure_b, p)
    dpa = effective_bulk_modulus(pressure_a, p) / v_a * (q_a - q_l - a1 * velocity)
    dpb = effective_bulk_modulus(pressure_b, p) / v_b * (q_b + q_l + a2 * velocity)
    return dpa, dpb


# ---------------------------------------------------------------------------------------------
# Forces


def friction_force(velocity, p: Params):
    """Cylinder friction (N), Eq. (12) generalised: ``C_v x2 + F_c tanh(x2 / v_c)``.

    Opposes motion (it is subtracted in :func:`actuator_force`); zero at rest, smooth."""
    v = jnp.asarray(velocity)
    return p.viscous_friction * v + p.coulomb_friction * jnp.tanh(v / p.coulomb_velocity)


# the envelope of coulomb_quadrature_error: the leg velocity's line shifted in time by up to this
# fraction of a substep either way, at COULOMB_ENVELOPE_SHIFTS points (docs/model.md section 6,
# "The estimate at friction reversals": measured on the six samples of --parts reversal)
COULOMB_ENVELOPE = 1.0 / 12.0
COULOMB_ENVELOPE_SHIFTS = 5


def _log_cosh(x):
    """log(2 cosh x), without overflow: |x| + log1p(exp(-2 |x|))."""
    ax = jnp.abs(x)
    return ax + jnp.log1p(jnp.exp(-2.0 * ax))


def coulomb_quadrature_error(v0, v1, p: Params, interval, substeps: int):
    """Estimate (N s, per leg, >= 0) of the error that classical RK4 with ``substeps`` equal
    steps makes in the Coulomb friction impulse ``int F_c tanh(x2 / v_c) dt`` over ``interval``
    seconds in which the leg velocity goes from ``v0`` to ``v1`` (m/s; shapes broadcast).

    Near a velocity reversal the friction switches by 2 F_c within a few v_c of x2 (v_c = 2
    mm/s; x2 changes by 10-110 mm/s per 1 ms tick there), i.e. within a fraction of a substep:
    the rate is smooth only on a scale the step does not resolve, and the embedded estimate, which
    compares two rates at the step's end, does not see the switch (docs/model.md section 6).
    This models x2 as linear in time over the interval, where RK4 integrates the friction as
    Simpson's rule (nodes at each substep's ends and middle), and compares that rule with the
    exact integral of the model, F_c v_c (L(x2_1) - L(x2_0)) / (x2_1 - x2_0), L = log cosh(x /
    v_c). The switch's position within a substep decides the rule's error (a sawtooth, with zeros
    where the rule happens to be exact), and the true crossing lies near but not at the model's,
    so the estimate is the largest |error| over the line shifted in time by up to
    ``COULOMB_ENVELOPE`` of a substep. Zero to round-off away from a reversal (tanh constant) and
    small for a slow crossing (tanh smooth on the substep's scale). Not differentiable (used only
    under ``stop_gradient``); no branch on values, so vmap-friendly."""
    v0 = jnp.asarray(v0)
    v1 = jnp.asarray(v1)
    dtype = jnp.result_type(v0, v1)
    vc = p.coulomb_velocity
    n = 2 * substeps + 1
    w = [1.0] + [4.0 if k % 2 else 2.0 for k in range(1, n - 1)] + [1.0]
    weights = jnp.asarray(w, dtype) * (interval / (6.0 * substeps))
    # the shifts (fractions of the interval) and, per shift, the rule's nodes on the line
    # x2(tau) = v0 + dv tau (tau in units of the interval): all in one array, so each step below
    # is one operation over (..., shift, node) instead of one per shift (a kernel each at B = 1)
    shifts = np.linspace(-COULOMB_ENVELOPE, COULOMB_ENVELOPE, COULOMB_ENVELOPE_SHIFTS) / substeps
    grid = jnp.asarray(shifts[:, None] + np.linspace(0.0, 1.0, n)[None, :], dtype)
    dv = v1 - v0
    x = (v0[..., None, None] + dv[..., None, None] * grid) / vc
    rule = jnp.sum(weights * jnp.tanh(x), -1)
    a, b = x[..., 0], x[..., -1]                     # the shifted line's ends, / v_c
    slow = jnp.abs(dv) < 1e-6 * vc
    dv_safe = jnp.where(slow, 1.0, dv)[..., None]
    exact = jnp.where(slow[..., None], interval * jnp.tanh(0.5 * (a + b)),
                      interval * vc * (_log_cosh(b) - _log_cosh(a)) / dv_safe)
    return p.coulomb_friction * jnp.max(jnp.abs(exact - rule), -1)


def end_stop_force(displacement, velocity, p: Params):
    """End-stop force (N, + extends) outside [0, S], smooth spring-damper (contract):

      pen_low = d softplus(-x1/d), pen_high = d softplus((x1 - S)/d),
      contact = sigmoid(-x1/d) + sigmoid((x1 - S)/d),
      F_stop = k_s (pen_low - pen_high) - c_s contact x2,   d = ``end_stop_smoothing``.

    Inside the stroke (more than ~30 d = 3 mm from an end) it is zero to float precision.
    """
    x1 = jnp.asarray(displacement)
    d = p.end_stop_smoothing
    pen_low = d * jax.nn.softplus(-x1 / d)
    pen_high = d * jax.nn.softplus((x1 - p.stroke) / d)
    contact = jax.nn.sigmoid(-x1 / d) + jax.nn.sigmoid((x1 - p.stroke) / d)
    return p.end_stop_stiffness * (pen_low - pen_high) - p.end_stop_damping * contact * velocity


def actuator_force(displacement, velocity, pressure_a, pressure_b, p: Params):
    """Force of the actuator on the mechanism along its leg (N, + extends), Eq. (13) second line:
    ``Q = A1 P_A - A2 P_B - F_f(x2) + F_stop(x1, x2)``. Shapes broadcast (normally (3,))."""
    a1, a2 = piston_areas(p)
    return (a1 * pressure_a - a2 * pressure_b - friction_force(velocity, p)
            + end_stop_force(displacement, velocity, p))


# ---------------------------------------------------------------------------------------------
# Spool


def saturate_valve_input(u):
    """``clip(u, -1, 1)`` (S_m = 1, Eq. 43). The gradient is 1 inside and exactly 0 outside the
    band (|u| > 1): a controller that saturates gets no gradient through this path."""
    return jnp.clip(u, -1.0, 1.0)


def spool_acceleration(spool_position, spool_velocity, valve_input, p: Params):
    """Second-order spool dynamics (1/s^2): ``x_v'' = w^2 (sat(u) - x_v) - 2 zeta w x_v'``,
    w = 2 pi ``spool_natural_frequency``, zeta = ``spool_damping``; u saturated by
    :func:`saturate_valve_input`. (Ideal valve option: x_v = ``saturate_valve_input(u)``.)"""
    w = 2.0 * jnp.pi * p.spool_natural_frequency
    u = saturate_valve_input(valve_input)
    return w * w * (u - spool_position) - 2.0 * p.spool_damping * w * spool_velocity


# ---------------------------------------------------------------------------------------------
# Root-finding helpers (elementwise blocks of n unknowns, stacked on axis 0)


def _block_solve(matvec, x_like, rhs):
    """Solve J y = rhs where ``matvec`` is linear and acts independently on each element (a block
    of n = x_like.shape[0] in (2, 3) unknowns per element): columns from n basis vectors, then
    Cramer's rule per element (cheap to compile, and the blocks here are well conditioned)."""
    n = x_like.shape[0]
    c = [matvec(jnp.zeros_like(x_like).at[k].set(1.0)) for k in range(n)]   # columns
    m = [[c[j][i] for j in range(n)] for i in range(n)]                     # m[row][col]
    if n == 2:
        det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
        y0 = (rhs[0] * m[1][1] - m[0][1] * rhs[1]) / det
        y1 = (m[0][0] * rhs[1] - rhs[0] * m[1][0]) / det
        return jnp.stack([y0, y1])
    if n == 3:
        def det3(a):
            return (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
                    - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
                    + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))
        det = det3(m)
        out = []
        for k in range(3):
            mk = [[rhs[i] if j == k else m[i][j] for j in range(3)] for i in range(3)]
            out.append(det3(mk) / det)
        return jnp.stack(out)
    raise ValueError(f"blocks of {n} unknowns are not supported")


def _bracketed_root(fun_and_slope, lo, hi, x0, iterations):
    """Safeguarded Newton (Newton-bisection, 'rtsafe') for an increasing scalar function, applied
    elementwise, fixed iteration count; ``fun_and_slope(x)`` returns (f(x), f'(x)). Requires fun(lo) <= 0 <= fun(hi); the bracket shrinks every
    iteration, Newton steps that leave it are replaced by bisection, so it converges for any
    monotone function (quadratically near a simple root). Not for differentiation: callers take
    the root under stop_gradient and supply the implicit derivative."""
    lo, hi, x0 = (jax.lax.stop_gradient(a) for a in (lo, hi, x0))
    x0 = jnp.clip(x0, lo, hi)

    def body(_, state):
        x, lo, hi = state
        f, df = fun_and_slope(x)
        lo = jnp.where(f < 0, x, lo)
        hi = jnp.where(f > 0, x, hi)
        x_n = x - f / df
        # non-strict: once converged x_n == x sits on the bracket end
        inside = (x_n >= lo) & (x_n <= hi) & jnp.isfinite(x_n)
        x_new = jnp.where(inside, x_n, 0.5 * (lo + hi))
        x_new = jnp.where(f == 0, x, x_new)
        return x_new, lo, hi

    x, _, _ = jax.lax.fori_loop(0, iterations, body, (x0, lo, hi))
    return x


def _supply_drop_root(o_s, o_t, r, lam, b0, span, p_cr, iterations):
    """Root a (Pa) of the increasing function
    ``R(a) = o_s g(a) + o_t g(a - span) + lam (a - b0) - r`` (g = regularised root, o_s, o_t > 0,
    lam >= 0). Here a is the drop across the supply land of a chamber, ``span = Ps - P0``, and
    ``o_t g(a - span) = -o_t g(P - P0)`` is the tank land.

    Bracket: with c = o_s + o_t, c g(a - span) <= o_s g(a) + o_t g(a - span) <= c g(a), so
    a_lo = min(g^-1(r/c), b0) and a_hi = max(span + g^-1(r/c), b0) bracket the root for every
    input (no division by lam). Start: the single-land (Eq. 16-17) estimate of the dominant land.
    """
    c = o_s + o_t
    s = _g_inverse(r / c, p_cr)
    lo = jnp.minimum(s, b0)
    hi = jnp.maximum(span + s, b0)
    guess = jnp.where(o_s >= o_t, _g_inverse(r / o_s, p_cr), span - _g_inverse(-r / o_t, p_cr))

    def fun_and_slope(a):
        f = o_s * _g(a, p_cr) + o_t * _g(a - span, p_cr) + lam * (a - b0) - r
        df = o_s * _g_prime(a, p_cr) + o_t * _g_prime(a - span, p_cr) + lam
        return f, df

    return _bracketed_root(fun_and_slope, lo, hi, guess, iterations)


def _smooth_clip(x, lo, hi, w_lo, w_hi):
    """Smooth clip to [lo, hi]: softplus smooth max with lo (scale w_lo), then smooth min with hi
    (scale w_hi). Deviates from the identity by < w e^(-distance / w) away from the bounds."""
    y = lo + w_lo * jax.nn.softplus((x - lo) / w_lo)
    return hi - w_hi * jax.nn.softplus((hi - y) / w_hi)


# ---------------------------------------------------------------------------------------------
# Equilibrium at rest


@functools.partial(jax.jit, static_argnames=("iterations",))
def equilibrium_pressures_and_spool(static_force, p: Params, iterations: int = 1):
    """Hold-still operating point of each actuator (x2 = 0): (spool_position, P_A, P_B).

    Solves, per actuator, zero net flow into both chambers and the force balance

      Q_PA - Q_AT - Q_L = 0,   Q_PB - Q_BT + Q_L = 0,   A1 P_A - A2 P_B = static_force

    (friction is zero at rest and the stop force zero inside the stroke, so static_force is the
    force the mechanism needs from the leg, e.g. about -12 N each at home).

    Solution. Because pos(x) pos(-x) = lap^2/4, write o_plus = (lap/2) z, o_minus = (lap/2) / z
    (z > 0, x_v = (lap/2)(z - 1/z)). The lands are mirror images: if P_A solves chamber A's
    balance with leak flow Q_L, then Ps + P0 - P_A solves chamber B's with the same Q_L, and each
    balance is monotone in its pressure, so P_A + P_B = Ps + P0 at rest, with or without leakage.
    Hence, exactly,
      P_A = (F + A2 (Ps + P0)) / (A1 + A2),  P_B = Ps + P0 - P_A,
      g_s z^2 - l z - g_t = 0  ->  z = (l + sqrt(l^2 + 4 g_s g_t)) / (2 g_s)
    with g_s = g(Ps - P_A), g_t = g(P_A - P0) (g the regularised root) and
    l = 2 C_L (P_A - P_B) / (K_Q lap) (unique: for a given spool each chamber's balance has one
    root, and the force grows monotonically with the spool). ``iterations`` Newton steps on the
    full 3x3 system in (log z, P_A, P_B) follow (analytic Jacobian; a fixed count, unrolled, so it
    jits; at the exact root they only remove round-off: they are a check, not a necessity). The gradient w.r.t. static_force and every Params leaf is that of the
    closed form, i.e. the implicit-function derivative of the residual system. Tests check the
    residuals and the gradient against finite differences.

    Args:
      static_force: (3,) N (any shape broadcasting with the leaves).
    Returns:
      (spool_position (-), P_A (Pa), P_B (Pa)), each of the broadcast shape. Without leakage the
      spool sits inside the lap region (|x_v| ~ lap: about -1.3e-4 for -12 N).
    A solution exists only for A1 P0 - A2 Ps < F < A1 Ps - A2 P0 (-7.6 kN .. 12.6 kN with the
    defaults: the piston force with one chamber at Ps and the other at P0); outside it the result
    is NaN.
    """
    a1, a2 = piston_areas(p)
    ps, p0, p_cr = p.supply_pressure, p.tank_pressure, p.laminar_pressure
    half_lap = 0.5 * p.spool_lap
    lam = p.internal_leakage / p.valve_flow_gain
    f = jnp.asarray(static_force)
    shape = jnp.broadcast_shapes(f.shape, jnp.shape(ps), jnp.shape(p0), jnp.shape(a1),
                                 jnp.shape(a2), jnp.shape(p_cr), jnp.shape(half_lap),
                                 jnp.shape(lam))
    f = jnp.broadcast_to(f, shape)

    def newton_step(x, c):
        """One Newton step on the 3x3 residual (analytic Jacobian, Cramer's rule)."""
        t, pa, pb = x[0], x[1], x[2]
        ps_, p0_, pc_, hl, lm, a1_, a2_, f_ = c
        ep, em = jnp.exp(t), jnp.exp(-t)
        gsa, gta, gsb, gtb = _g(ps_ - pa, pc_), _g(pa - p0_, pc_), _g(ps_ - pb, pc_), _g(pb - p0_, pc_)
        ql = lm * (pa - pb)
        r = jnp.stack([hl * (ep * gsa - em * gta) - ql,
                       hl * (em * gsb - ep * gtb) + ql,
                       (a1_ * pa - a2_ * pb - f_) / a1_])
        j_at = hl * (ep * gsa + em * gta)
        j_aa = -hl * (ep * _g_prime(ps_ - pa, pc_) + em * _g_prime(pa - p0_, pc_)) - lm
        j_bt = -hl * (em * gsb + ep * gtb)
        j_bb = -hl * (em * _g_prime(ps_ - pb, pc_) + ep * _g_prime(pb - p0_, pc_)) - lm

        def matvec(y):
            return jnp.stack([j_at * y[0] + j_aa * y[1] + lm * y[2],
                              j_bt * y[0] + lm * y[1] + j_bb * y[2],
                              y[1] - (a2_ / a1_) * y[2]])

        return x - _block_solve(matvec, x, r)

    pa0 = (f + a2 * (ps + p0)) / (a1 + a2)
    pb0 = ps + p0 - pa0
    g_s, g_t = _g(ps - pa0, p_cr), _g(pa0 - p0, p_cr)
    ell = lam * (pa0 - pb0) / half_lap
    # two algebraically equal forms of the positive root, each free of cancellation on its side;
    # each branch gets a harmless input where it is not used (no inf/NaN in either gradient)
    pos = ell >= 0
    ell_p, ell_n = jnp.where(pos, ell, 0.0), jnp.where(pos, 0.0, ell)
    z_p = (ell_p + jnp.sqrt(ell_p * ell_p + 4.0 * g_s * g_t)) / (2.0 * g_s)
    z_n = 2.0 * g_t / (jnp.sqrt(ell_n * ell_n + 4.0 * g_s * g_t) - ell_n)
    z = jnp.where(pos, z_p, z_n)
    x0 = jnp.stack([jnp.log(z), pa0, pb0])
    # Newton polish for the value (on non-differentiated copies); the derivative is that of the
    # exact closed form, i.e. the implicit-function derivative of the residual system.
    consts = jax.lax.stop_gradient((ps, p0, p_cr, half_lap, lam, a1, a2, f))
    polished = jax.lax.stop_gradient(x0)
    for _ in range(iterations):           # unrolled: a fixed, small count
        polished = newton_step(polished, consts)
    x = x0 + jax.lax.stop_gradient(polished - x0)
    return p.spool_lap * jnp.sinh(x[0]), x[1], x[2]


# ---------------------------------------------------------------------------------------------
# Reduced model (Eq. 16-18)


def turbulent_quasi_static_pressures(velocity, spool_position, p: Params):
    """The paper's closed form, Eq. (16-17), for reference: ideal turbulent lands, no lap, no
    leakage. For x_v > 0: P_A = Ps - (A1 x2 / (K_Q x_v))^2, P_B = P0 + (A2 x2 / (K_Q x_v))^2;
    for x_v < 0: P_A = P0 + (...)^2, P_B = Ps - (...)^2 (written with sign(x2) so that it also
    holds for flow against the valve). Singular at x_v = 0 and unbounded: not for simulation."""
    a1, a2 = piston_areas(p)
    x2 = jnp.asarray(velocity)
    xv = jnp.asarray(spool_position)
    k = p.valve_flow_gain
    da = jnp.sign(x2) * (a1 * x2 / (k * xv)) ** 2
    db = jnp.sign(x2) * (a2 * x2 / (k * xv)) ** 2
    pos = xv > 0
    pa = jnp.where(pos, p.supply_pressure - da, p.tank_pressure + da)
    pb = jnp.where(pos, p.tank_pressure + db, p.supply_pressure - db)
    return pa, pb


@functools.partial(jax.jit, static_argnames=("bounded", "iterations", "leak_iterations"))
def quasi_static_pressures(velocity, spool_position, p: Params, *, bounded: bool = True,
                           pressure_max=None, iterations: int = 20,
                           leak_iterations: int = 32):
    """Quasi-static chamber pressures of the reduced model, Eq. (16-17) regularised: (P_A, P_B).

    The pressures at which the regularised valve flows (the SAME law as :func:`valve_flows`)
    balance the piston flows, i.e. dP/dt = 0 in :func:`pressure_rates`:

      Q_PA - Q_AT - Q_L = A1 x2,    Q_PB - Q_BT + Q_L = -A2 x2.

    As E' -> infinity the full model's pressures converge to these (Tikhonov; the boundary layer
    is exponentially stable, Eq. 19-35). For |dp| >> p_cr and |x_v| >> lap they reduce to the
    turbulent closed form (:func:`turbulent_quasi_static_pressures`).

    Solution. For a given leak flow each equation is increasing in the drop across its chamber's
    supply land and is solved by a bracketed safeguarded Newton iteration (``iterations`` fixed
    steps; the bracket c g(a - (Ps - P0)) <= valve flow <= c g(a), c the sum of the two openings,
    holds for every input; start: the single-land Eq. 16-17 estimate), robust for any x_v including
    0 and any x2 (converges in <= 10 steps over x_v in [-1, 1], |x2| <= 0.5 m/s). With leakage
    (C_L > 0) the outer unknown is the pressure difference d = P_A - P_B that drives the leak:
    psi(d) = P_A(C_L d) - P_B(C_L d) - d is decreasing with slope <= -1, its root lies between 0
    and psi(0), and it is solved by the same safeguarded Newton (``leak_iterations`` steps, stopped
    early once converged; a single evaluation when every C_L is 0). The derivative (w.r.t.
    velocity, spool position and every Params leaf) is implicit (one Newton step with a frozen
    Jacobian from the non-differentiated root: value = root, derivative = -J^-1 dr/d(inputs)),
    never through the iterations. In float32 the roots carry ~1e-7 relative error (pressure resolution
    ~1 Pa at Ps), which near x2 = 0 is a large fraction of the tiny balanced flows; harmless.
    The function is jitted (so that eager calls reuse one compilation); inside an outer jit it is
    simply inlined.

    Physical range: when the valve is (nearly) closed while the piston moves, the flow balance
    asks for pressures far outside [P0, Ps]: the expanding chamber's root goes below P0 and even
    below zero absolute (in the full model that chamber cavitates: E(P) -> 0 holds it within a
    few kPa of 0 Pa),
    and the compressed chamber's root rises without bound above Ps (in the full model the
    pressure builds until the motion stops). With ``bounded=True`` (default) the root is mapped
    smoothly into [0, pressure_max]: a softplus floor at 0 Pa (scale cavitation_pressure,
    2e3 Pa by default; < 1e-9 Pa change at P >= P0) and a softplus ceiling at
    ``pressure_max`` (default 2 Ps; scale Ps / 100), a stand-in for port relief valves that keeps
    the reduced plant from producing unbounded forces (the full model has no relief valve, so the
    two plants differ there by design). There the gradient w.r.t. x2 and x_v fades to zero. ``bounded=False`` returns the raw roots (leakage is evaluated on the raw roots).

    Args:
      velocity: x2 (m/s); spool_position: x_v (-); shapes broadcast (normally (3,)).
    Returns (P_A, P_B) in Pa.
    """
    a1, a2 = piston_areas(p)
    ps, p0, p_cr, k = p.supply_pressure, p.tank_pressure, p.laminar_pressure, p.valve_flow_gain
    lam = p.internal_leakage / k
    x2 = jnp.asarray(velocity)
    xv = jnp.asarray(spool_position)
    o_p, o_m = valve_openings(xv, p)
    shape = jnp.broadcast_shapes(x2.shape, o_p.shape, jnp.shape(ps), jnp.shape(p0),
                                 jnp.shape(a1), jnp.shape(a2), jnp.shape(k), jnp.shape(p_cr),
                                 jnp.shape(lam))
    span = ps - p0
    r_a = a1 * x2 / k            # flow demands / K_Q (opening x sqrt(Pa))
    r_b = -a2 * x2 / k

    def residual(x):
        pa, pb = x[0], x[1]
        qa, qb = valve_flows(xv, pa, pb, p)
        ql = leakage_flow(pa, pb, p)
        return jnp.stack([(qa - ql) / k - r_a, (qb + ql) / k - r_b])

    def solve():
        sg = jax.lax.stop_gradient
        o_p_, o_m_, ra, rb, ps_, sp, pc, lm = (sg(jnp.broadcast_to(v, shape)) for v in
                                                (o_p, o_m, r_a, r_b, ps, span, p_cr, lam))
        zero = jnp.zeros((2,) + tuple(shape), ps_.dtype)
        # both chambers in one vectorised solve, stacked on a new leading axis:
        # A: supply land o_plus, tank land o_minus, demand r_a + lam d, unknown a = Ps - P_A
        # B: supply land o_minus, tank land o_plus, demand r_b - lam d, unknown b = Ps - P_B
        o_s, o_t = jnp.stack([o_p_, o_m_]), jnp.stack([o_m_, o_p_])
        demand, sign = jnp.stack([ra, rb]), jnp.stack([jnp.ones_like(ra), -jnp.ones_like(ra)])
        eps = jnp.finfo(ps_.dtype).eps

        def chambers(d):
            """Raw (P_A, P_B) for the leak flow lam d, and d(P_A - P_B)/d(d)."""
            ab = _supply_drop_root(o_s, o_t, demand + sign * lm * d, zero, zero, sp, pc,
                                   iterations)
            slope = o_s * _g_prime(ab, pc) + o_t * _g_prime(ab - sp, pc)
            return ps_ - ab[0], ps_ - ab[1], -lm / slope[0] - lm / slope[1]

        # Leak: the increasing function -psi(d) = d - (P_A - P_B)(d) has its root between 0 and
        # d0 = (P_A - P_B)(0) (slope >= 1), so the first evaluation at d = 0 sets the bracket.
        # It can span many decades (d0 ~ 1e13 Pa for a closed valve and a moving piston), so
        # bisection halves it in w = asinh(d / p_cr) (decades in a few steps), and a Newton step
        # is taken only if it stays inside the bracket and is shorter than half the step before
        # last (as in Numerical Recipes' rtsafe). Without leakage the first evaluation is exact
        # and the loop stops there.
        def body(state):
            i, d, lo, hi, step_last, step_old, _, _, _ = state
            pa, pb, slope = chambers(d)
            f = d - (pa - pb)
            df = 1.0 - slope
            first = i == 0
            lo = jnp.where(first, jnp.minimum(d, d - f), jnp.where(f < 0, d, lo))
            hi = jnp.where(first, jnp.maximum(d, d - f), jnp.where(f > 0, d, hi))
            step = f / df
            d_n = d - step
            small = jnp.abs(step) <= 16.0 * eps * (jnp.abs(d) + pc)  # converged: stay
            good = ((d_n >= lo) & (d_n <= hi) & jnp.isfinite(d_n)
                    & ((2.0 * jnp.abs(step) <= jnp.abs(step_old)) | small))
            d_b = pc * jnp.sinh(0.5 * (jnp.arcsinh(lo / pc) + jnp.arcsinh(hi / pc)))
            d_new = jnp.where(good, d_n, d_b)
            d_new = jnp.where(f == 0, d, d_new)
            done = jnp.all(small | (f == 0)) | (first & jnp.all(lm == 0))
            return (i + 1, d_new, lo, hi, jnp.where(good, step, d - d_b), step_last, done,
                    pa, pb)

        def keep_going(state):
            return (state[0] < leak_iterations + 1) & jnp.logical_not(state[6])

        z, big = zero[0], jnp.full(shape, jnp.inf, ps_.dtype)
        # while_loop (early exit, also under vmap): the solve is never differentiated (all its
        # inputs are stop_gradient-ed); the Newton step below supplies the derivative.
        out = jax.lax.while_loop(keep_going, body, (0, z, z, z, big, big, jnp.array(False), z, z))
        return jnp.stack([out[7], out[8]])

    # Implicit derivative without custom_root: one Newton step from the (non-differentiated)
    # root, x = x* - J(x*)^-1 r(x*, inputs) with J held constant. Its value is the root (the
    # step only removes round-off) and its derivative is exactly -J^-1 dr/d(inputs).
    x_star = jax.lax.stop_gradient(solve())
    pa_s, pb_s = x_star[0], x_star[1]
    res = residual(x_star)
    sg = jax.lax.stop_gradient
    o_p_, o_m_, pc_, ps_, p0_, lm_ = (sg(v) for v in (o_p, o_m, p_cr, ps, p0, lam))
    g_a = o_p_ * _g_prime(ps_ - pa_s, pc_) + o_m_ * _g_prime(pa_s - p0_, pc_) + lm_
    g_b = o_m_ * _g_prime(ps_ - pb_s, pc_) + o_p_ * _g_prime(pb_s - p0_, pc_) + lm_
    # J = [[-g_a, lm], [lm, -g_b]], det = g_a g_b - lm^2 > 0
    det = g_a * g_b - lm_ * lm_
    pa = pa_s - (-g_b * res[0] - lm_ * res[1]) / det
    pb = pb_s - (-lm_ * res[0] - g_a * res[1]) / det
    if bounded:
        p_hi = 2.0 * ps if pressure_max is None else pressure_max
        w_lo = p.cavitation_pressure
        w_hi = 0.01 * ps
        pa = _smooth_clip(pa, 0.0, p_hi, w_lo, w_hi)
        pb = _smooth_clip(pb, 0.0, p_hi, w_lo, w_hi)
    return pa, pb


def reduced_actuator_force(velocity, spool_position, p: Params, displacement=None, **kwargs):
    """Actuator force of the reduced model (N, + extends), Eq. (18):
    ``A1 h1 - A2 h2 - F_f(x2)`` with (h1, h2) = :func:`quasi_static_pressures` (the paper's
    ``C_v x_v`` is a misprint for the friction ``C_v x2``; friction is the same as the full
    model's). If ``displacement`` is given the end-stop force :func:`end_stop_force` is added.
    ``kwargs`` go to :func:`quasi_static_pressures`."""
    a1, a2 = piston_areas(p)
    h1, h2 = quasi_static_pressures(velocity, spool_position, p, **kwargs)
    force = a1 * h1 - a2 * h2 - friction_force(velocity, p)
    if displacement is not None:
        force = force + end_stop_force(displacement, velocity, p)
    return force
