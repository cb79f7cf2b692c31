"""Hard engineering constraints of a tuning problem, handled by an augmented Lagrangian.

Each constraint is a smooth function of the rollout, written g_j(theta) <= 0 and scaled so that
g_j = 1 is a clear violation (the scale is the constraint's own unit of "a lot"):

- ``force_max`` (N): peak |leg force| <= F_max.
  g = (Fmax~ - F_max) / F_max, Fmax~ = T logsumexp(|F| / T) over time and legs with
  T = F_max / 500 (>= the max, by at most T ln(3N): 1.7 % of F_max over 2 s at 1 kHz, less
  when the peak is broad), so g <= 0 implies the true peak is within the limit.
- ``p_min`` (Pa, absolute): lowest chamber pressure >= p_min (no cavitation).
  g = (p_min - pmin~) / 1e5, pmin~ = -T logsumexp(-p / T) over time, legs and both chambers,
  T = 2 kPa (<= the min, by at most T ln(6N) ~ 19 kPa over 2 s).
- ``saturation_max`` (s): time with the valve saturated (|u| > ``u_sat`` of the loss config)
  <= s_max. g = (s~ - s_max) / max(s_max, 0.01 s), s~ the smooth count of samples above u_sat
  (the loss's saturation sigmoid) times dt, over the loss window.

A limit of None switches its constraint off. The true (non-smooth) values are reported beside
the smooth ones in :func:`constraint_report` (``tuning.methods.TuneResult.feasibility``).

The augmented Lagrangian (Powell-Hestenes-Rockafellar, inequality form) that the methods
minimise in place of the loss, with multipliers lambda_j >= 0 and penalty mu > 0:

    L(theta) = loss + sum_j [max(0, lambda_j + mu g_j)^2 - lambda_j^2] / (2 mu)

After each inner solve: lambda_j <- max(0, lambda_j + mu g_j); mu <- mu x ``mu_growth`` if the
worst violation did not fall below ``decrease`` x its previous value. The outer loop ends when
the constraints hold to ``tolerance`` (g_j <= tolerance) and the loss changed by less than the
method's rtol, or on the budget (tuning/methods.py, ``AugmentedLagrangian``). Each penalty term
is a square of max(0, .), so Levenberg-Marquardt sees it as extra residuals.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

__all__ = ["Constraints", "constraint_values", "constraint_report", "check_constraints",
           "CONSTRAINT_NAMES"]

CONSTRAINT_NAMES = ("force_max", "p_min", "saturation_max")
_PRESSURE_SCALE = 1e5
_PRESSURE_TEMPERATURE = 2e3


@dataclasses.dataclass(frozen=True)
class Constraints:
    """Limits (None: off). force_max N; p_min Pa absolute; saturation_max s. Hashable."""

    force_max: float | None = None
    p_min: float | None = None
    saturation_max: float | None = None

    @property
    def active(self) -> tuple[str, ...]:
        return tuple(n for n in CONSTRAINT_NAMES if getattr(self, n) is not None)

    @property
    def size(self) -> int:
        return len(self.active)


def check_constraints(c: Constraints, where: str = "constraints") -> Constraints:
    """ValueError naming the key, the value and what is allowed."""
    for name in CONSTRAINT_NAMES:
        v = getattr(c, name)
        if v is None:
            continue
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        need = {"force_max": "a finite number of newtons > 0",
                "p_min": "a finite absolute pressure in Pa, >= -1e5",
                "saturation_max": "a finite number of seconds >= 0"}[name]
        if ok:
            ok = {"force_max": v > 0, "p_min": v >= -1e5, "saturation_max": v >= 0}[name]
        if not ok:
            raise ValueError(f"{where}.{name} = {v!r} is not allowed: must be {need} "
                             "(or absent: off)")
    return c


def _smooth_min(x, temperature):
    return -temperature * jax.scipy.special.logsumexp(-x / temperature)


def constraint_values(traj, c: Constraints, loss_config):
    """(g (k,) smooth scaled constraint values, feasible when <= 0; true (k,) the non-smooth
    quantities in their units: peak |F| N, min chamber pressure Pa, saturated time s), k =
    ``c.size``, in the order of ``c.active``."""
    from .loss import smooth_max

    dtype = traj.q.dtype
    g, true = [], []
    if c.force_max is not None:
        f_abs = jnp.sqrt(traj.actuator_force**2 + 1.0)
        g.append((smooth_max(f_abs, c.force_max / 500.0) - c.force_max) / c.force_max)
        true.append(jnp.max(jnp.abs(traj.actuator_force)))
    if c.p_min is not None:
        p = jnp.concatenate([traj.pressure_a.reshape(-1), traj.pressure_b.reshape(-1)])
        g.append((c.p_min - _smooth_min(p, _PRESSURE_TEMPERATURE)) / _PRESSURE_SCALE)
        true.append(jnp.min(p))
    if c.saturation_max is not None:
        mask = (traj.t >= loss_config.t_start).astype(dtype)
        dt = traj.t[1] - traj.t[0]
        width = loss_config.saturation_width
        u_abs = jnp.sqrt(traj.valve_input**2 + width**2)
        frac = jnp.max(jax.nn.sigmoid((u_abs - loss_config.u_sat) / width), axis=-1)
        s_smooth = jnp.sum(mask * frac) * dt
        g.append((s_smooth - c.saturation_max) / max(c.saturation_max, 0.01))
        hard = jnp.any(jnp.abs(traj.valve_input) > loss_config.u_sat, axis=-1)
        true.append(jnp.sum(mask * hard) * dt)
    if not g:
        z = jnp.zeros((0,), dtype)
        return z, z
    return jnp.stack(g).astype(dtype), jax.lax.stop_gradient(jnp.stack(true).astype(dtype))


def constraint_report(c: Constraints, g, true, tolerance: float = 0.0) -> dict:
    """{name: {"limit", "value" (true, units), "g" (smooth, scaled), "unit", "satisfied"}} plus
    "feasible" (every true value within its limit, up to ``tolerance`` in the scaled units of
    the module docstring; None values: not finite) and "tolerance"."""
    out, ok_all = {}, True
    units = {"force_max": "N", "p_min": "Pa", "saturation_max": "s"}
    for i, name in enumerate(c.active):
        limit = float(getattr(c, name))
        value = float(true[i])
        gi = float(g[i])
        scale = {"force_max": limit, "p_min": _PRESSURE_SCALE,
                 "saturation_max": max(limit, 0.01)}[name]
        excess = (limit - value) if name == "p_min" else (value - limit)
        ok = math.isfinite(value) and math.isfinite(gi) and excess <= tolerance * scale
        ok_all &= ok
        out[name] = {"limit": limit, "value": value if math.isfinite(value) else None,
                     "g": gi if math.isfinite(gi) else None, "unit": units[name],
                     "satisfied": bool(ok)}
    out["feasible"] = bool(ok_all)
    out["tolerance"] = float(tolerance)
    return out
