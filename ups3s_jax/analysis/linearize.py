"""Linearisation of the plant and of the sampled-data closed loop (docs/analysis.md section 1).

Plant (continuous time). The full plant (``PlantConfig()``: pressure states, second-order valve)
is linearised by ``jax.jacfwd`` of :func:`ups3s_jax.plant.plant_rhs` at a trim point:

    dx/dt = A dx + B du,   dy = C dx + D du

  states  (18) roll, pitch, yaw (rad); omega_x, omega_y, omega_z (rad/s, in {N}); P_A1..3,
               P_B1..3 (Pa); x_v1..3 (-), xdot_v1..3 (1/s)  (the fields of ``PlantState``)
  inputs  (6)  u1..3 valve commands (-), tau_x, tau_y, tau_z external torque on the platform
               (N m, in {N}; the rollout's ``disturbance`` torque)
  outputs (6)  x1_1..3 actuator displacements (m), roll, pitch, yaw (rad)

The default trim is the static equilibrium at home (``plant.initial_state``: pressures and spool
offset from the hydraulics' equilibrium solver, every rate zero). ``q`` picks another attitude;
``qdot`` a *moving* trim (:func:`plant_trim`): legs moving at x2 = J W qdot with omega, pressures
and spool stationary, the valve passing the piston flows (only q changes; a frozen-time point).

Closed loop (discrete time, control period T). The rollout holds the valve command over each
period (zero-order hold) and the controller runs once per tick on the measured state of the tick.
That is a sampled-data system, linearised exactly as such:

  plant    x_{k+1} = Ad x_k + Bd (u_k, tau_k),  [Ad Bd; 0 I] = expm([A B; 0 0] T)
  control  xc_{k+1} = Ac xc_k + Bc (y_k, r_k),  u_k = Cc xc_k + Dc (y_k, r_k)
           (jacfwd of the controller's public ``step`` at its trim state)

with y_k = (x1, q) of x_k (ideal sensors: the quantisation and noise are not linearised) and
r_k = (q_ref, qdot_ref) of the reference sample (the leg reference r = l(q_ref) - L_min and
rdot = J W qdot_ref follow inside, with the plant's geometry as in the rollout). Composed:

  states  plant (18) + controller (its state pytree, flattened; names from the pytree paths)
  inputs  q_ref roll/pitch/yaw (rad), qdot_ref roll/pitch/yaw (rad/s), tau_x..z (N m, held
          over the period), d_u1..3 (a disturbance added to the valve command)
  outputs x1_1..3, roll, pitch, yaw, u1..3 (the controller's command)

Closed-loop trim: the controller starts from ``init`` at the plant trim's measurement and
reference (zero tracking error) and takes ``settle_ticks`` steps along it (its filters settle).
At a static trim the pair is then moved to the closed loop's own equilibrium by Newton on
(plant_rhs(x, u(x, xc)) = 0, xc = xc_next(x, xc)) (a PID's integral settles on the trim spool
offset; a law without integral action settles at the small steady error that gives it; the
derivative with respect to gains and parameters is the implicit one). The Newton Jacobian is
assembled from the linearisation's own pieces (plant A, B, C; controller jacobians), so one loop
body holds the only copy of the jacfwd programs (``_closed_loop_equilibrium``). At a moving trim
or an explicit point the controller state is used as settled / given;
``LoopParts.input_mismatch`` is then the controller's command minus the valve input the plant
was linearised at.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax.flatten_util import ravel_pytree

from ..control.base import Measurement, ReferenceSample
from ..dynamics import inverse_dynamics
from ..kinematics import (actuator_displacement, angular_velocity_map, leg_jacobian,
                          leg_lengths, min_leg_length)
from ..params import Params, home_attitude, piston_areas
from .. import hydraulics as hyd
from ..plant import PlantConfig, PlantState, initial_state, plant_rhs

__all__ = ["StateSpace", "LoopParts", "linearize", "linearize_plant", "linearize_loop",
           "discretize", "plant_trim", "PLANT_STATES", "PLANT_INPUTS", "PLANT_OUTPUTS",
           "LOOP_INPUTS", "LOOP_OUTPUTS"]

_AXES = ("roll", "pitch", "yaw")
PLANT_STATES = (_AXES + ("omega_x", "omega_y", "omega_z")
                + tuple(f"P_A{i}" for i in (1, 2, 3)) + tuple(f"P_B{i}" for i in (1, 2, 3))
                + tuple(f"x_v{i}" for i in (1, 2, 3)) + tuple(f"xdot_v{i}" for i in (1, 2, 3)))
PLANT_INPUTS = ("u1", "u2", "u3", "tau_x", "tau_y", "tau_z")
PLANT_OUTPUTS = ("x1_1", "x1_2", "x1_3") + _AXES
LOOP_INPUTS = (tuple(f"q_ref_{a}" for a in _AXES) + tuple(f"qdot_ref_{a}" for a in _AXES)
               + ("tau_x", "tau_y", "tau_z", "d_u1", "d_u2", "d_u3"))
LOOP_OUTPUTS = PLANT_OUTPUTS + ("u1", "u2", "u3")


@dataclasses.dataclass(frozen=True, eq=False)
class StateSpace:
    """A linear system x' = A x + B u, y = C x + D u (continuous, ``dt`` None) or
    x_{k+1} = A x_k + B u_k (discrete, sample time ``dt`` s). A pytree (the arrays are leaves,
    the names and dt static), so it passes through ``jit``/``grad``.

    A (n, n), B (n, m), C (p, n), D (p, m); states / inputs / outputs: names (tuples of str);
    x0 (n,), u0 (m,), y0 (p,): the trim point (absolute values, SI), or None.
    """

    A: Any
    B: Any
    C: Any
    D: Any
    states: tuple = ()
    inputs: tuple = ()
    outputs: tuple = ()
    dt: float | None = None
    x0: Any = None
    u0: Any = None
    y0: Any = None

    @property
    def discrete(self) -> bool:
        return self.dt is not None

    def index(self, kind: str, names) -> list[int]:
        """Positions of ``names`` (a name or a sequence) among ``kind`` ('states', 'inputs' or
        'outputs'); ``ValueError`` naming an unknown one and the allowed names."""
        pool = getattr(self, kind)
        names = (names,) if isinstance(names, str) else tuple(names)
        out = []
        for n in names:
            if n not in pool:
                raise ValueError(f"{kind[:-1]} {n!r} is not allowed: must be one of {list(pool)}")
            out.append(pool.index(n))
        return out

    def select(self, inputs=None, outputs=None) -> "StateSpace":
        """The subsystem from some inputs to some outputs (names; None keeps all)."""
        ii = list(range(len(self.inputs))) if inputs is None else self.index("inputs", inputs)
        oo = list(range(len(self.outputs))) if outputs is None else self.index("outputs", outputs)
        ii_, oo_ = jnp.asarray(ii, int), jnp.asarray(oo, int)
        return dataclasses.replace(
            self, B=self.B[:, ii_], C=self.C[oo_], D=self.D[oo_][:, ii_],
            inputs=tuple(self.inputs[i] for i in ii), outputs=tuple(self.outputs[o] for o in oo),
            u0=None if self.u0 is None else self.u0[ii_],
            y0=None if self.y0 is None else self.y0[oo_])

    def poles(self):
        """Eigenvalues of A (complex (n,)); for a discrete system the z-plane poles."""
        return jnp.linalg.eigvals(self.A)


jax.tree_util.register_dataclass(StateSpace, data_fields=["A", "B", "C", "D", "x0", "u0", "y0"],
                                 meta_fields=["states", "inputs", "outputs", "dt"])


class LoopParts(NamedTuple):
    """The pieces of a linearised sampled-data loop (all at the same trim).

    plant: continuous plant StateSpace (PLANT_* names); plant_d: its exact ZOH discretisation;
    controller: discrete StateSpace of the controller step, inputs (x1_1..3, att_roll..yaw,
    q_ref_*, qdot_ref_*), outputs u1..3; closed: the composed closed loop (LOOP_* names);
    input_mismatch (3,): controller command at the point minus the valve input the plant was
      linearised at (zero at a static trim, where both sit at the closed loop's equilibrium).
    """

    plant: StateSpace
    plant_d: StateSpace
    controller: StateSpace
    closed: StateSpace
    input_mismatch: Any


# ---------------------------------------------------------------------------------------------
# trim


def _flat_state(s: PlantState):
    return jnp.concatenate([jnp.asarray(f) for f in s])


def _unflat_state(x) -> PlantState:
    return PlantState(*(x[3 * i:3 * i + 3] for i in range(6)))


def plant_trim(p: Params, q=None, qdot=None, newton_iterations: int = 30):
    """A trim point of the full plant: (PlantState, valve input u (3,)).

    q (3,) rad (default home); qdot (3,) rad/s (default zero: the static equilibrium of
    ``plant.initial_state``). With qdot != 0 the legs move at x2 = J W qdot and the state is a
    *moving* trim: omega = W qdot constant (the leg forces are ``inverse_dynamics(q, omega, 0)``
    plus friction), pressures and spool stationary, i.e. per leg the valve passes the piston
    flows (dP_A/dt = dP_B/dt = 0) while A1 P_A - A2 P_B = that force. Solved per leg by Newton in
    (x_v, P_A, P_B) from the static solution with the spool shifted by the flow demand
    A1 x2 / (K_Q sqrt(Ps - P_A)); ``newton_iterations`` fixed steps (jittable). Not meant for
    differentiation (no implicit gradient); the static trim is differentiable.
    """
    q = home_attitude(p) if q is None else jnp.asarray(q)
    state = initial_state(q, p)
    if qdot is None:
        return state, state.spool_position
    qdot = jnp.asarray(qdot, state.q.dtype)
    omega = angular_velocity_map(q) @ qdot
    x1 = actuator_displacement(q, p)
    x2 = leg_jacobian(q, p) @ omega
    need = inverse_dynamics(q, omega, jnp.zeros_like(omega), p)
    a1, a2 = piston_areas(p)
    force_needed = need + hyd.friction_force(x2, p) - hyd.end_stop_force(x1, x2, p)
    scale = jnp.asarray([1.0, 1e6, 1e6], state.q.dtype)

    def residual(z, x1_i, x2_i, f_i):
        xv, pa, pb = z[0], z[1] * 1e6, z[2] * 1e6
        dpa, dpb = hyd.pressure_rates(x1_i, x2_i, pa, pb, xv, p)
        va, vb = hyd.chamber_volumes(x1_i, p)
        e = p.bulk_modulus
        return jnp.stack([dpa * va / e / p.valve_flow_gain, dpb * vb / e / p.valve_flow_gain,
                          (a1 * pa - a2 * pb - f_i) / (a1 * 1e6)])

    def solve_leg(x1_i, x2_i, f_i, xv0, pa0, pb0):
        xv0 = xv0 + a1 * x2_i / (p.valve_flow_gain * jnp.sqrt(p.supply_pressure - pa0))
        z = jnp.stack([xv0, pa0, pb0]) / scale

        def body(_, z):
            r = residual(z, x1_i, x2_i, f_i)
            jac = jax.jacfwd(residual)(z, x1_i, x2_i, f_i)
            return z - jnp.linalg.solve(jac, r)

        return jax.lax.fori_loop(0, newton_iterations, body, z) * scale

    z = jax.vmap(solve_leg)(x1, x2, force_needed, state.spool_position, state.pressure_a,
                            state.pressure_b)
    trim = PlantState(q, omega, z[:, 1], z[:, 2], z[:, 0], jnp.zeros_like(q))
    return trim, trim.spool_position


# ---------------------------------------------------------------------------------------------
# plant


def _check_config(config: PlantConfig):
    config.check()
    if config != PlantConfig():
        raise ValueError(f"PlantConfig = {config} is not allowed for linearisation: only the "
                         "full model with the dynamic valve (PlantConfig()) has every state "
                         "dynamic; the reduced model and the ideal valve make states algebraic")


def _plant_outputs(x, p: Params):
    q = x[:3]
    return jnp.concatenate([leg_lengths(q, p) - min_leg_length(p), q])


def linearize_plant(p: Params, state: PlantState | None = None, u=None, q=None, qdot=None,
                    config: PlantConfig = PlantConfig()) -> StateSpace:
    """Continuous-time linearisation of the plant at (state, u) by ``jax.jacfwd``.

    Args:
      p: plant parameters; state: a PlantState, default the trim of :func:`plant_trim` at
        (q, qdot); u: (3,) valve input at the point (default the trim's, i.e. the spool).
      config: must be ``PlantConfig()`` (full model, dynamic valve).
    Returns: StateSpace with PLANT_STATES / PLANT_INPUTS / PLANT_OUTPUTS, dt None, and the point
    in x0, u0 (valve inputs and zero torque), y0.
    """
    _check_config(config)
    return _linearize_plant(p, state, u, q, qdot, config)


@functools.partial(jax.jit, static_argnames=("config",))
def _linearize_plant(p, state, u, q, qdot, config):
    if state is None:
        state, u_trim = plant_trim(p, q, qdot)
        u = u_trim if u is None else u
    elif u is None:
        u = state.spool_position
    x0 = _flat_state(state)
    u0 = jnp.concatenate([jnp.asarray(u, x0.dtype), jnp.zeros(3, x0.dtype)])

    def f(x, w):
        rates = plant_rhs(_unflat_state(x), w[:3], p, (jnp.zeros(3, x.dtype), w[3:]), config)
        return _flat_state(rates)

    a, b = jax.jacfwd(f, argnums=(0, 1))(x0, u0)
    c = jax.jacfwd(_plant_outputs)(x0, p)
    d = jnp.zeros((c.shape[0], u0.shape[0]), x0.dtype)
    return StateSpace(a, b, c, d, PLANT_STATES, PLANT_INPUTS, PLANT_OUTPUTS, None, x0, u0,
                      _plant_outputs(x0, p))


def discretize(sys: StateSpace, dt: float) -> StateSpace:
    """Exact zero-order-hold discretisation over ``dt`` s: expm([A B; 0 0] dt) = [Ad Bd; 0 I]
    (``jax.scipy.linalg.expm``, differentiable). C and D are unchanged."""
    if sys.discrete:
        raise ValueError(f"discretize: the system is already discrete (dt = {sys.dt})")
    if not dt > 0:
        raise ValueError(f"dt = {dt!r} is not allowed: must be > 0 s")
    n, m = sys.B.shape
    aug = jnp.zeros((n + m, n + m), sys.A.dtype).at[:n, :n].set(sys.A).at[:n, n:].set(sys.B)
    # the plant's entries span ~15 decades (rad against Pa): a diagonal similarity D^-1 M D
    # (powers of two, held constant, so it is undone exactly and the derivative is untouched)
    # brings the norm down before scaling and squaring
    d = jax.lax.stop_gradient(_balance(aug * dt))
    e = jsl.expm((aug * dt) * d[None, :] / d[:, None], max_squarings=40)
    e = e * d[:, None] / d[None, :]
    return dataclasses.replace(sys, A=e[:n, :n], B=e[:n, n:], dt=float(dt))


def _balance(m, sweeps: int = 8):
    """Diagonal scaling d (powers of 2) with D^-1 M D of balanced row and column norms (the
    idea of LAPACK's gebal, a few fixed sweeps)."""
    d = jnp.ones(m.shape[0], m.dtype)
    a = jnp.abs(m) * (1.0 - jnp.eye(m.shape[0], dtype=m.dtype))
    for _ in range(sweeps):
        b = a * d[None, :] / d[:, None]
        col = jnp.sum(b, 0)
        row = jnp.sum(b, 1)
        ok = (col > 0) & (row > 0)
        f = jnp.where(ok, jnp.exp2(jnp.round(0.5 * jnp.log2(jnp.where(ok, row / jnp.where(
            ok, col, 1.0), 1.0)))), 1.0)
        d = d * f
    return d


# ---------------------------------------------------------------------------------------------
# closed loop


def _state_names(tree) -> tuple:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    names = []
    for path, leaf in leaves:
        base = "ctrl" + jax.tree_util.keystr(path)
        size = int(np.prod(np.shape(leaf)))
        names += [base] if size == 1 and np.ndim(leaf) == 0 else \
            [f"{base}[{i}]" for i in range(size)]
    return tuple(names)


def _reference_sample(t, q_ref, qdot_ref, p: Params) -> ReferenceSample:
    w = angular_velocity_map(q_ref)
    r = leg_lengths(q_ref, p) - min_leg_length(p)
    rdot = leg_jacobian(q_ref, p) @ (w @ qdot_ref)
    return ReferenceSample(t, q_ref, qdot_ref, r, rdot)


def linearize_loop(p: Params, controller, gains=None, q=None, qdot=None, *,
                   state: PlantState | None = None, ctrl_state=None, reference=None, u=None,
                   dt: float | None = None, settle_ticks: int = 50,
                   equilibrium: bool = True, config: PlantConfig = PlantConfig()) -> LoopParts:
    """Linearise the sampled-data closed loop of ``controller`` on the plant ``p``.

    Args:
      p: true plant parameters. controller: any controller with the public ``init`` / ``step``
        (and ``default_gains()``); gains: its gains (default hand-set).
      q, qdot: the trim (see :func:`plant_trim`), used when ``state`` is None.
      state, ctrl_state, reference, u: an explicit point instead of a trim (e.g. a sample of a
        closed-loop trajectory): plant state, controller state, ReferenceSample (the reference
        attitude and rate are read from it) and the valve input applied there. ``ctrl_state``
        None settles the controller as for a trim.
      dt: control period s (default the controller's ``dt`` if it has one, else 1e-3).
      settle_ticks: controller steps along the trim before linearising.
      equilibrium: at a static trim, move to the closed loop's own equilibrium (module
        docstring). False linearises at the plant's static equilibrium with the settled
        controller (zero tracking error; the command differs from the trim input by
        ``input_mismatch``, ~1e-4 valve units at home): one linearisation instead of the
        equilibrium's Newton passes (each a linearisation), for tuning loops.
    Returns: LoopParts (continuous plant, ZOH plant, controller, closed loop, input mismatch).
    """
    gains = controller.default_gains() if gains is None else gains
    dt = float(dt if dt is not None else getattr(controller, "dt", 1e-3))
    _check_config(config)
    return _linearize_loop(p, controller, gains, q, qdot, state, ctrl_state, reference, u, dt,
                           int(settle_ticks), bool(equilibrium), config)


@functools.partial(jax.jit, static_argnames=("controller", "dt", "settle_ticks", "equilibrium",
                                             "config"))
def _linearize_loop(p, controller, gains, q, qdot, state, ctrl_state, reference, u, dt,
                    settle_ticks, equilibrium, config):
    trim = (equilibrium and state is None and ctrl_state is None and qdot is None
            and u is None)
    if state is None:
        state, u_trim = plant_trim(p, q, qdot)
    else:
        u_trim = state.spool_position
    u_trim = u_trim if u is None else jnp.asarray(u)
    dtype = state.q.dtype
    t0 = jnp.zeros((), dtype)
    if reference is None:
        qdot_ref = jnp.zeros(3, dtype) if qdot is None else jnp.asarray(qdot, dtype)
        reference = _reference_sample(t0, state.q, qdot_ref, p)
    q_ref0, qdot_ref0 = jnp.asarray(reference.q, dtype), jnp.asarray(reference.qdot, dtype)
    t0 = jnp.asarray(reference.t, dtype)
    r0 = jnp.concatenate([q_ref0, qdot_ref0])
    y_trim = _plant_outputs(_flat_state(state), p)

    if ctrl_state is None:
        # measurement of the plant state; along a moving trim the legs move at x2 = J omega
        x1dot = leg_jacobian(state.q, p) @ state.omega
        qdot_true = jnp.linalg.solve(angular_velocity_map(state.q), state.omega)

        def meas(k):
            tk = t0 + k * dt
            return Measurement(tk, y_trim[:3] + k * dt * x1dot, y_trim[3:] + k * dt * qdot_true)

        def ref(k):
            return _reference_sample(t0 + k * dt, q_ref0 + k * dt * qdot_ref0, qdot_ref0, p)

        start = -settle_ticks
        cs = controller.init(meas(start), ref(start), gains)

        def body(cs, k):
            cs, _ = controller.step(cs, meas(k), ref(k), gains)
            return cs, None

        ks = jnp.arange(start, 0, dtype=dtype)
        ctrl_state, _ = jax.lax.scan(body, cs, ks)

    flat_c, unravel = ravel_pytree(ctrl_state)

    def ctrl_map(xc, y, r):
        m = Measurement(t0, y[:3], y[3:])
        rs = _reference_sample(t0, r[:3], r[3:], p)
        new, u_c = controller.step(unravel(xc), m, rs, gains)
        return ravel_pytree(new)[0], jnp.asarray(u_c)

    if trim:
        # the closed loop's own equilibrium near the plant trim (plant at rest under the
        # controller's command, controller state a fixed point of its step: a PID's integral
        # holds the trim spool; a law without integral action settles at a small steady error),
        # by Newton steps whose Jacobian is assembled from the linearisation's own pieces
        z, pieces = _closed_loop_equilibrium(p, _flat_state(state), flat_c, r0, ctrl_map,
                                             config)
        flat_c = z[18:]
    else:
        pieces = _loop_pieces(p, _flat_state(state), flat_c, r0, ctrl_map, config, u_trim)
    plant, (ac, bcy, bcr, cc, dcy, dcr), _, u_c0 = pieces
    u_trim = plant.u0[:3]
    plant_d = discretize(plant, dt)
    x0 = plant.x0
    y0 = plant.y0
    nc = flat_c.shape[0]
    cnames = _state_names(ctrl_state)
    meas_names = ("x1_1", "x1_2", "x1_3", "att_roll", "att_pitch", "att_yaw")
    ctrl_inputs = meas_names + LOOP_INPUTS[:6]
    controller_sys = StateSpace(ac, jnp.concatenate([bcy, bcr], 1), cc,
                                jnp.concatenate([dcy, dcr], 1), cnames, ctrl_inputs,
                                ("u1", "u2", "u3"), dt, flat_c, jnp.concatenate([y0, r0]), u_c0)

    ad, bd, c = plant_d.A, plant_d.B, plant_d.C
    bdu, bdt = bd[:, :3], bd[:, 3:]
    n = ad.shape[0]
    a_cl = jnp.block([[ad + bdu @ dcy @ c, bdu @ cc], [bcy @ c, ac]])
    zeros = lambda r, k: jnp.zeros((r, k), dtype)  # noqa: E731
    b_cl = jnp.block([[bdu @ dcr, bdt, bdu], [bcr, zeros(nc, 3), zeros(nc, 3)]])
    c_cl = jnp.block([[c, zeros(6, nc)], [dcy @ c, cc]])
    d_cl = jnp.block([[zeros(6, 6), zeros(6, 6)], [dcr, zeros(3, 6)]])
    closed = StateSpace(a_cl, b_cl, c_cl, d_cl, PLANT_STATES + cnames, LOOP_INPUTS, LOOP_OUTPUTS,
                        dt, jnp.concatenate([x0, flat_c]),
                        jnp.concatenate([r0, jnp.zeros(6, dtype)]),
                        jnp.concatenate([y0, u_c0]))
    del n
    return LoopParts(plant, plant_d, controller_sys, closed, u_c0 - u_trim)


class _Pieces(NamedTuple):
    plant: StateSpace          # continuous plant at (x, u)
    controller: tuple          # jacobians (ac, bcy, bcr, cc, dcy, dcr) of the controller step
    residual: Any              # (plant rates at (x, u), xc - xc_next)
    u_c: Any                   # the controller's command at (x, xc)


def _loop_pieces(p, x, xc, r0, ctrl_map, config, u=None) -> _Pieces:
    """Everything the closed loop is assembled from, at plant state x and controller state xc:
    the plant's jacfwd linearisation at valve input ``u`` (default the controller's command
    there), the jacfwd of the controller step, and the residual of the closed loop's
    equilibrium (plant rates under that input, controller state minus its next value)."""
    y = _plant_outputs(x, p)

    def with_value(*args):
        out = ctrl_map(*args)
        return out, out

    jac, (xc_new, u_c) = jax.jacfwd(with_value, argnums=(0, 1, 2), has_aux=True)(xc, y, r0)
    (ac, bcy, bcr), (cc, dcy, dcr) = jac
    u_p = u_c if u is None else jnp.asarray(u, x.dtype)
    plant = _linearize_plant(p, _unflat_state(x), u_p, None, None, config)
    rates = _flat_state(plant_rhs(_unflat_state(x), u_p, p, None, config))
    return _Pieces(plant, (ac, bcy, bcr, cc, dcy, dcr),
                   jnp.concatenate([rates, xc - xc_new]), u_c)


def _closed_loop_equilibrium(p, x0, xc0, r0, ctrl_map, config, iterations: int = 3):
    """(z = (plant state, controller state), pieces at z) at the closed loop's equilibrium
    plant_rhs(x, u(x, xc)) = 0, xc = xc_next(x, xc), by Newton from (x0, xc0).

    The Newton Jacobian of R = (f(x, u(x, xc)), xc - g(x, xc)) is made of the linearisation's
    own pieces, [[A + B_u D_y C, B_u C_c], [-B_y C, I - A_c]], so one loop body holds the only
    copy of the plant's and the controller's jacfwd: ``iterations`` passes, each evaluating the
    pieces at z_k and stepping to z_{k+1}; returned are the last pass's z and its pieces
    (z_{K-1}; from the plant trim, ~1e-4 valve units off, two Newton steps reach round-off:
    ``tests/test_analysis.py`` checks the residual). The former program (a separate jacfwd of
    the residual, chord iterations, then the linearisation at the root) compiled ~3x slower than
    the linearisation alone (docs/analysis.md section 1). Differentiable: the derivative of a
    converged Newton iterate is the implicit one, -J^-1 dR/dtheta."""
    n = x0.shape[0]
    z0 = jnp.concatenate([x0, xc0])

    def evaluate(z):
        return _loop_pieces(p, z[:n], z[n:], r0, ctrl_map, config)

    def newton(z, pc: _Pieces):
        a, b, c = pc.plant.A, pc.plant.B[:, :3], pc.plant.C
        ac, bcy, _, cc, dcy, _ = pc.controller
        jac = jnp.block([[a + b @ dcy @ c, b @ cc],
                         [-bcy @ c, jnp.eye(ac.shape[0], dtype=a.dtype) - ac]])
        # equilibrated by powers of two (the states span rad to Pa), so the scaling is exact
        sg = jax.lax.stop_gradient
        col = sg(jnp.exp2(jnp.round(jnp.log2(jnp.max(jnp.abs(jac), 0) + 1e-300))))
        js = jac / col[None, :]
        row = sg(jnp.exp2(jnp.round(jnp.log2(jnp.max(jnp.abs(js), 1) + 1e-300))))
        return z - jnp.linalg.solve(js / row[:, None], pc.residual / row) / col

    def body(_, carry):
        z = carry[0]
        pc = evaluate(z)
        return newton(z, pc), z, pc

    blank = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(evaluate, z0))
    _, z, pieces = jax.lax.fori_loop(0, iterations, body, (z0, z0, blank))
    return z, pieces


def linearize(p: Params, controller=None, gains=None, q=None, qdot=None, **kwargs) -> StateSpace:
    """Linearise the plant (``controller`` None: continuous time, :func:`linearize_plant`) or the
    sampled-data closed loop with ``controller`` (discrete time at its control period,
    :func:`linearize_loop`; returns ``LoopParts.closed``). See the module docstring for the
    states, inputs and outputs. ``kwargs`` go to the function named.
    """
    if controller is None:
        if gains is not None:
            raise ValueError("gains given without a controller: pass controller= too")
        return linearize_plant(p, q=q, qdot=qdot, **kwargs)
    return linearize_loop(p, controller, gains, q, qdot, **kwargs).closed
