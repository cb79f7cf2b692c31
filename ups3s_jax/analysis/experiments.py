"""Experiments on the full nonlinear rollout, each with its linear prediction (docs/analysis.md
sections 4-5): multisine frequency responses, attitude steps, external torque steps (with the
realised stiffness and damping), and linearisations along a closed-loop trajectory.

All runs use ideal sensors (no noise, no quantisation: the linearisation does not see them
either), the default RolloutConfig (RK4, 2 substeps per 1 ms tick) and start at rest in the
closed loop's equilibrium at home (``plant.initial_state``).

The external torque enters as the rollout's ``disturbance`` torque (N m, in {N}, held per tick),
the same input ``tau_x..z`` of the linearisation: no new plant input was needed.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..control.base import Controller, Measurement
from ..dynamics import mass_matrix
from ..params import Params, home_attitude
from ..references import Reference
from ..rollout import RolloutConfig, reference_samples
from ..sensors import SensorConfig
from ..simulation import compiled_rollout
from .frequency import frequency_response, reference_response
from .linearize import LoopParts, linearize_loop, linearize_plant
from .response import fit_impedance, frf_h1, multisine, step_metrics

__all__ = ["ValveExcitation", "reference_frf", "valve_frf", "torque_frf", "attitude_step",
           "torque_step", "linear_step", "points_along", "TorqueStepResult", "RECORD_TICKS"]

_AXES = ("roll", "pitch", "yaw")


class ExcitationGains(NamedTuple):
    """Gains of :class:`ValveExcitation`: the wrapped controller's gains (None for the open
    loop), the valve offset (3,) added to every command, and the excitation table (N, 3)."""

    base: Any
    offset: Any
    table: Any


@dataclasses.dataclass(frozen=True)
class ValveExcitation(Controller):
    """A controller wrapper for identification: u_k = base controller's command (or 0 when
    ``base`` is None: the open loop) + offset + table[k]. The table rides in the gains, so one
    compiled rollout serves any excitation of the same length."""

    base: Controller | None = None
    dt: float = 1e-3

    family: ClassVar[str] = "valve_excitation"
    gains_type: ClassVar[type] = ExcitationGains

    def default_gains(self):
        raise ValueError("ValveExcitation has no hand-set gains: pass ExcitationGains")

    def init(self, measurement: Measurement, reference, gains: ExcitationGains):
        base = None if self.base is None else self.base.init(measurement, reference, gains.base)
        return (base, jnp.zeros((), jnp.int32))

    def step(self, state, measurement: Measurement, reference, gains: ExcitationGains):
        base, k = state
        if self.base is None:
            u = jnp.zeros(3, measurement.displacement.dtype)
        else:
            base, u = self.base.step(base, measurement, reference, gains.base)
        u = u + gains.offset + gains.table[jnp.minimum(k, gains.table.shape[0] - 1)]
        return (base, k + 1), u


RECORD_TICKS = 10_000
"""Every experiment's rollout is padded to this many ticks (the reference held at its last
sample, the disturbance zero) and cut back to its own length: one compiled rollout per
controller family then serves the steps, the torque steps, the frequency responses and the
paper motion (a 10 s rollout runs in ~0.1 s; each compile of a new length took 30-100 s on the
shared 2-core machine). ``diverged`` of a padded run covers the padded tail too."""


def _rollout(p, controller, gains, reference, disturbance=None, config=RolloutConfig()):
    n = reference.t.shape[0]
    m = max(n, RECORD_TICKS)
    dt = float(reference.t[1] - reference.t[0]) if n > 1 else config.dt
    pad = m - n
    dtype = reference.q.dtype
    if disturbance is None:
        disturbance = (jnp.zeros((n, 3), dtype), jnp.zeros((n, 3), dtype))
    if pad:
        def hold(a):
            return jnp.concatenate([a, jnp.broadcast_to(a[-1], (pad,) + a.shape[1:])])

        reference = Reference(jnp.concatenate([reference.t, reference.t[-1] + dt * jnp.arange(
            1, pad + 1, dtype=reference.t.dtype)]), hold(reference.q),
            jnp.concatenate([reference.qdot, jnp.zeros((pad, 3), reference.qdot.dtype)]))
        disturbance = tuple(jnp.concatenate([jnp.asarray(d, dtype), jnp.zeros((pad, 3), dtype)])
                            for d in disturbance)
    traj = compiled_rollout(p, controller, gains, reference, jax.random.PRNGKey(0),
                            SensorConfig.ideal(), config,
                            tuple(jnp.asarray(d, dtype) for d in disturbance))
    return jax.tree.map(lambda a: a[:n] if getattr(a, "ndim", 0) and a.shape[0] == m else a,
                        traj)


def _home_reference(p: Params, n: int, dt: float) -> Reference:
    t = jnp.arange(n) * dt
    q = jnp.broadcast_to(home_attitude(p), (n, 3))
    return Reference(t, q, jnp.zeros((n, 3)))


# ---------------------------------------------------------------------------------------------
# frequency responses


def reference_frf(p: Params, controller, gains, axis: int = 0, amplitude: float = 1e-3,
                  f_min: float = 0.5, f_max: float = 40.0, period_s: float = 2.0,
                  periods: int = 4, seed: int = 0, parts: LoopParts | None = None) -> dict:
    """Closed-loop reference -> attitude FRF on ``axis`` of the nonlinear loop: a periodic
    multisine of peak ``amplitude`` rad about home on that axis (qdot analytic), one period
    discarded, H1 with one-period boxcar segments; and the linear prediction (the sampled-data
    linearisation at home, :func:`reference_response`) at the same frequencies.

    Returns dict: f (K,) Hz, H (K,) complex, coherence (K,), linear (K,) complex, rms_error of
    the attitude (rad), peak |u| (valve)."""
    dt = float(getattr(controller, "dt", 1e-3))
    n_p = int(round(period_s / dt))
    x, xd, fk = multisine(n_p, 1.0 / dt, f_min, f_max, amplitude, periods + 1, seed)
    n = x.shape[0]
    q = np.tile(np.asarray(home_attitude(p)), (n, 1))
    qd = np.zeros((n, 3))
    q[:, axis] += x
    qd[:, axis] = xd
    ref = Reference(jnp.arange(n) * dt, jnp.asarray(q), jnp.asarray(qd))
    traj = _rollout(p, controller, gains, ref)
    u_in = x[n_p:]
    y = np.asarray(traj.q)[n_p:, axis] - float(np.asarray(home_attitude(p))[axis])
    f, h, coh = frf_h1(u_in, y, 1.0 / dt, n_p, overlap=0.0, window="boxcar")
    idx = np.searchsorted(f, fk)
    parts = linearize_loop(p, controller, gains) if parts is None else parts
    lin = np.asarray(reference_response(parts.closed, jnp.asarray(fk)))[:, axis, axis]
    err = np.asarray(traj.q - traj.q_ref)[n_p:, axis]
    return dict(f=fk, H=h[idx], coherence=coh[idx], linear=lin,
                rms_error=float(np.sqrt(np.mean(err**2))),
                peak_valve=float(np.abs(np.asarray(traj.valve_input)).max()),
                diverged=bool(traj.diverged))


def torque_frf(p: Params, controller, gains, axis: int = 0, amplitude: float = 100.0,
               f_min: float = 0.5, f_max: float = 40.0, period_s: float = 2.0,
               periods: int = 4, seed: int = 0, parts: LoopParts | None = None) -> dict:
    """The realised dynamic compliance of the nonlinear loop: a periodic multisine external
    torque of peak ``amplitude`` N m about {N} axis ``axis`` on the platform held at home (the
    reference constant), one period discarded, H1 from torque to that axis's attitude with
    one-period boxcar segments; and the linear prediction (tau -> attitude of the sampled-data
    linearisation). Returns dict: f (K,) Hz, H (K,) complex compliance rad/(N m), coherence,
    linear (K,), peak deflection (rad); 1 / H is the dynamic stiffness."""
    dt = float(getattr(controller, "dt", 1e-3))
    n_p = int(round(period_s / dt))
    x, _, fk = multisine(n_p, 1.0 / dt, f_min, f_max, amplitude, periods + 1, seed)
    n = x.shape[0]
    tau = np.zeros((n, 3))
    tau[:, axis] = x
    traj = _rollout(p, controller, gains, _home_reference(p, n, dt),
                    (jnp.zeros((n, 3)), jnp.asarray(tau)))
    y = np.asarray(traj.q)[n_p:, axis] - float(np.asarray(home_attitude(p))[axis])
    f, h, coh = frf_h1(x[n_p:], y, 1.0 / dt, n_p, overlap=0.0, window="boxcar")
    idx = np.searchsorted(f, fk)
    parts = linearize_loop(p, controller, gains) if parts is None else parts
    name = ("tau_x", "tau_y", "tau_z")[axis]
    lin = np.asarray(frequency_response(parts.closed.select(inputs=(name,), outputs=(
        _AXES[axis],)), jnp.asarray(fk)))[:, 0, 0]
    return dict(f=fk, H=h[idx], coherence=coh[idx], linear=lin,
                peak_deflection=float(np.abs(y).max()), diverged=bool(traj.diverged))


def valve_frf(p: Params, amplitude: float = 0.02, valve: int = 0, f_min: float = 0.5,
              f_max: float = 100.0, period_s: float = 2.0, periods: int = 4, seed: int = 0,
              dt: float = 1e-3) -> dict:
    """Open-loop valve input -> leg displacement FRF of the nonlinear plant: a multisine of peak
    ``amplitude`` (valve units) on ``valve`` around the trim spool offset, the other valves held
    at the trim (open loop: :class:`ValveExcitation` with no base controller), every leg's x1
    recorded; H1 against the linear prediction of the ZOH plant (``plant_d``) at the same
    frequencies. Returns dict: f, H (K, 3) complex (legs), coherence (K, 3), linear (K, 3),
    linear_same_experiment (K, 3): the linear model's response to the same input run through the
    same estimator, drift (m, the largest net leg displacement over the run)."""
    n_p = int(round(period_s / dt))
    x, _, fk = multisine(n_p, 1.0 / dt, f_min, f_max, amplitude, periods + 1, seed)
    n = x.shape[0]
    table = np.zeros((n, 3))
    table[:, valve] = x
    plant = linearize_plant(p)
    u0 = plant.u0[:3]
    ctrl = ValveExcitation(None, dt)
    traj = _rollout(p, ctrl, ExcitationGains(None, u0, jnp.asarray(table)),
                    _home_reference(p, n, dt))
    x1 = np.asarray(traj.displacement)
    # the open-loop plant integrates: the legs drift, so each period's line is removed
    f, h, coh = frf_h1(x[n_p:], x1[n_p:], 1.0 / dt, n_p, overlap=0.0, window="boxcar",
                       detrend="linear")
    idx = np.searchsorted(f, fk)
    from .linearize import discretize  # noqa: PLC0415

    plant_d = discretize(plant, dt).select(inputs=(f"u{valve + 1}",),
                                           outputs=("x1_1", "x1_2", "x1_3"))
    lin = np.asarray(frequency_response(plant_d, jnp.asarray(fk)))[:, :, 0]
    # the linear model through the same experiment: its response to the same input from rest,
    # through the same estimator (the open loop's slow modes, a ~0.12 1/s pressure leak and the
    # integrating legs, do not settle in one discarded period: their transient leaks into every
    # bin, for the linear model as for the rollout, so that is the like-for-like comparison)
    a, b, c = (np.asarray(m) for m in (plant_d.A, plant_d.B, plant_d.C))
    state = np.zeros(a.shape[0])
    y_lin = np.zeros((n, 3))
    for k in range(n):
        y_lin[k] = c @ state
        state = a @ state + b[:, 0] * x[k]
    _, h_lin, _ = frf_h1(x[n_p:], y_lin[n_p:], 1.0 / dt, n_p, overlap=0.0, window="boxcar",
                         detrend="linear")
    return dict(f=fk, H=h[idx], coherence=coh[idx], linear=lin, linear_same_experiment=h_lin[idx],
                drift=float(np.abs(x1 - x1[0]).max()), diverged=bool(traj.diverged))


# ---------------------------------------------------------------------------------------------
# steps


def linear_step(closed, input_index: int, size: float, n: int, t_step_ticks: int = 0):
    """Response (n, outputs) of the discrete linear system ``closed`` to a step of ``size`` on
    input ``input_index`` at tick ``t_step_ticks`` (numpy recursion from rest)."""
    a, b, c, d = (np.asarray(m) for m in (closed.A, closed.B, closed.C, closed.D))
    x = np.zeros(a.shape[0])
    out = np.zeros((n, c.shape[0]))
    for k in range(n):
        u = np.zeros(b.shape[1])
        if k >= t_step_ticks:
            u[input_index] = size
        out[k] = c @ x + d @ u
        x = a @ x + b @ u
    return out


def attitude_step(p: Params, controller, gains, axis: int = 0, size: float = 1e-3,
                  t_step: float = 0.1, duration: float = 1.5,
                  parts: LoopParts | None = None) -> dict:
    """A step of ``size`` rad in the reference attitude on ``axis`` (qdot_ref = 0: a true step,
    the leg reference jumps with it) at ``t_step`` s: metrics of the nonlinear response and of
    the linear prediction. Returns dict(nonlinear=StepMetrics, linear=StepMetrics, t, q (N,),
    q_linear (N,))."""
    dt = float(getattr(controller, "dt", 1e-3))
    n = int(round(duration / dt))
    k0 = int(round(t_step / dt))
    ref = _home_reference(p, n, dt)
    q = np.asarray(ref.q).copy()
    q[k0:, axis] += size
    ref = ref._replace(q=jnp.asarray(q))
    traj = _rollout(p, controller, gains, ref)
    t = np.asarray(traj.t)
    y = np.asarray(traj.q)[:, axis] - float(np.asarray(home_attitude(p))[axis])
    parts = linearize_loop(p, controller, gains) if parts is None else parts
    yl = linear_step(parts.closed, axis, size, n, k0)[:, 3 + axis]
    return dict(nonlinear=step_metrics(t, y, t_step, 0.0, target=size),
                linear=step_metrics(t, yl, t_step, 0.0, target=size), t=t, q=y, q_linear=yl,
                diverged=bool(traj.diverged))


class TorqueStepResult(NamedTuple):
    """Response to an external torque step on one axis.

    peak: largest |deflection| (rad); final: deflection at the end (rad, mean of the last
    10 %); recovery_time: s after the step until |deflection| stays below 10 % of the peak
    (inf if it does not, e.g. a finite static stiffness); static_stiffness: torque / final
    (N m/rad; inf if final is 0); fit: ImpedanceFit of the transient (apparent K and C);
    linear_peak, linear_final: the same from the linearisation; linear_static_stiffness:
    1 / (DC compliance of the linearisation); t, q, q_linear: the records.
    """

    peak: float
    final: float
    recovery_time: float
    static_stiffness: float
    fit: Any
    linear_peak: float
    linear_final: float
    linear_static_stiffness: float
    t: Any
    q: Any
    q_linear: Any


def torque_step(p: Params, controller, gains, axis: int = 0, torque: float = 100.0,
                t_step: float = 0.1, duration: float = 2.0,
                parts: LoopParts | None = None) -> TorqueStepResult:
    """External torque step of ``torque`` N m about {N} axis ``axis`` at ``t_step`` s on the
    platform at rest at home (reference constant): peak deflection and recovery of the nonlinear
    loop and of its linearisation, and the apparent stiffness K and damping C from
    :func:`fit_impedance` over the response (H the mass matrix's diagonal entry of that axis)."""
    dt = float(getattr(controller, "dt", 1e-3))
    n = int(round(duration / dt))
    k0 = int(round(t_step / dt))
    tau = np.zeros((n, 3))
    tau[k0:, axis] = torque
    traj = _rollout(p, controller, gains, _home_reference(p, n, dt),
                    (jnp.zeros((n, 3)), jnp.asarray(tau)))
    t = np.asarray(traj.t)
    home = np.asarray(home_attitude(p))
    y = np.asarray(traj.q)[:, axis] - home[axis]
    w = np.asarray(traj.omega)[:, axis]
    parts = linearize_loop(p, controller, gains) if parts is None else parts
    ti = parts.closed.inputs.index(("tau_x", "tau_y", "tau_z")[axis])
    yl = linear_step(parts.closed, ti, torque, n, k0)[:, 3 + axis]

    def summarise(v):
        after = t >= t_step
        peak_i = int(np.argmax(np.abs(v) * after))
        peak = float(v[peak_i])
        final = float(np.mean(v[-max(1, n // 10):]))
        small = np.abs(v) < 0.1 * abs(peak)
        late = np.where(~small & after)[0]
        rec = (t[late[-1] + 1] - t_step) if late.size and late[-1] + 1 < n else np.inf
        if abs(final) >= 0.1 * abs(peak):
            rec = np.inf
        return peak, final, float(rec)

    peak, final, rec = summarise(y)
    lpeak, lfinal, _ = summarise(yl)
    h_axis = float(np.asarray(mass_matrix(home_attitude(p), p))[axis, axis])
    fit = fit_impedance(t, y, w, tau[:, axis], h_axis, t_start=t_step)
    a, b, c = (np.asarray(m) for m in (parts.closed.A, parts.closed.B, parts.closed.C))
    dc = c @ np.linalg.solve(np.eye(a.shape[0]) - a, b[:, ti])
    lin_k = float(1.0 / dc[3 + axis]) if dc[3 + axis] != 0 else np.inf
    static = torque / final if final != 0 else np.inf
    return TorqueStepResult(peak, final, rec, float(static), fit, lpeak, lfinal, lin_k, t, y, yl)


# ---------------------------------------------------------------------------------------------
# along a trajectory


def points_along(p: Params, controller, gains, reference: Reference, times) -> list:
    """Linearisations of the sampled-data loop at points of a closed-loop trajectory: the
    nonlinear rollout of ``reference`` (ideal sensors) is run, the controller's states are
    replayed over its measurements, and at each of ``times`` (s) the loop is linearised at
    (plant state, controller state, reference sample, valve input) of that tick (a frozen-time
    linearisation; the plant is not at rest there). Returns a list of (t, LoopParts)."""
    traj = _rollout(p, controller, gains, reference)
    refs = reference_samples(reference, p)
    meas_all = Measurement(refs.t, traj.displacement, traj.q)
    m0 = jax.tree.map(lambda a: a[0], meas_all)
    r0 = jax.tree.map(lambda a: a[0], refs)
    cs0 = controller.init(m0, r0, gains)

    def body(cs, inputs):
        m, r = inputs
        new, _ = controller.step(cs, m, r, gains)
        return new, cs

    _, states = jax.lax.scan(body, cs0, (meas_all, refs))
    dt = float(getattr(controller, "dt", 1e-3))
    out = []
    from ..plant import PlantState  # noqa: PLC0415

    for tk in times:
        k = int(round(tk / dt))
        st = PlantState(traj.q[k], traj.omega[k], traj.pressure_a[k], traj.pressure_b[k],
                        traj.spool_position[k], _spool_velocity(traj, k, dt))
        cs = jax.tree.map(lambda a: a[k], states)
        ref_k = jax.tree.map(lambda a: a[k], refs)
        out.append((float(refs.t[k]), linearize_loop(p, controller, gains, state=st,
                                                     ctrl_state=cs, reference=ref_k,
                                                     u=traj.valve_input[k])))
    return out


def _spool_velocity(traj, k, dt):
    """The trajectory does not record the spool rate; central difference of the spool."""
    sp = traj.spool_position
    lo, hi = max(k - 1, 0), min(k + 1, sp.shape[0] - 1)
    return (sp[hi] - sp[lo]) / ((hi - lo) * dt)
