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
- ``yaw_damping_min`` (-, in (-1, 1)): damping ratio of the closed loop's yaw mode >= zeta_min.
  g = (zeta_min - zeta) / 0.05 (a shortfall of 0.05 in the ratio: g = 1), zeta from
  ``ups3s_jax.analysis.yaw_damping_from_closed`` (docs/analysis.md section 3) of the sampled-data
  loop linearised at home (``linearize_loop``, ``equilibrium=False``: the tuning-loop form, within
  ~1e-3 of the closed loop's own equilibrium) **without the Coulomb friction**: at rest the
  smoothed friction's slope F_c / v_c damps the yaw mode to ~0.43 whatever the gains, while the
  moving legs (|v| >> v_c) do not have that damping (docs/analysis.md section 6), so the
  friction-free linearisation is the mode the tracking run rings in. It is slightly *negative*
  for the hand-set compound gains (-0.044: without friction the linear loop at home would grow
  in yaw; in the tracking run the friction at each leg reversal holds it) and more negative for
  gains that ring over 10 s (-0.135 for the 7-gain compound gains tuned on 2 s with the
  yaw-rate term, benchmarks/results/tuning_methods.json of 2026-12-13), so a useful limit can be
  negative: "no less damped than the hand-set gains". Where no oscillatory pole is left in the
  yaw band
  (``YAW_BAND_HZ``) the mode no longer rings: zeta counts as 1 (satisfied, no gradient).
- ``gain_margin_min`` (ratio > 1): simultaneous gain margin >= g_min (all three valve commands
  scaled at once, ``gain_margin_from_parts``, the same linearisation *with* the friction, as in
  docs/analysis.md section 3: 7.23 for the hand-set compound gains; without friction the loop
  at home is unstable and has no margin). g = ln(g_min / gm) / ln 2 (a
  factor 2 short: g = 1). A loop unstable at k = 1 (gm NaN) counts as gm = 1 (violated).

The last two are functions of the gains and the plant, not of the rollout: the problem computes
them (:func:`loop_values`) from the same theta and plant sample as the rollout and passes them to
:func:`constraint_values`.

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
           "loop_values", "scaled_excess", "CONSTRAINT_NAMES", "LOWER_LIMITS", "LOOP_NAMES"]

CONSTRAINT_NAMES = ("force_max", "p_min", "saturation_max", "yaw_damping_min",
                    "gain_margin_min")
# limits that the value must stay above (the worst of a batch of plants is its minimum)
LOWER_LIMITS = ("p_min", "yaw_damping_min", "gain_margin_min")
# computed from the linearised loop (gains and plant), not from the rollout
LOOP_NAMES = ("yaw_damping_min", "gain_margin_min")
UNITS = {"force_max": "N", "p_min": "Pa", "saturation_max": "s", "yaw_damping_min": "-",
         "gain_margin_min": "ratio"}
_PRESSURE_SCALE = 1e5
_PRESSURE_TEMPERATURE = 2e3
_DAMPING_SCALE = 0.05


@dataclasses.dataclass(frozen=True)
class Constraints:
    """Limits (None: off). force_max N; p_min Pa absolute; saturation_max s; yaw_damping_min
    (damping ratio of the friction-free yaw mode, in (-1, 1)); gain_margin_min (ratio > 1;
    2 = 6 dB). Hashable."""

    force_max: float | None = None
    p_min: float | None = None
    saturation_max: float | None = None
    yaw_damping_min: float | None = None
    gain_margin_min: float | None = None

    @property
    def active(self) -> tuple[str, ...]:
        return tuple(n for n in CONSTRAINT_NAMES if getattr(self, n) is not None)

    @property
    def size(self) -> int:
        return len(self.active)

    @property
    def needs_loop(self) -> bool:
        """Whether a constraint on the linearised loop is on (:func:`loop_values` needed)."""
        return any(getattr(self, n) is not None for n in LOOP_NAMES)


def check_constraints(c: Constraints, where: str = "constraints") -> Constraints:
    """ValueError naming the key, the value and what is allowed."""
    for name in CONSTRAINT_NAMES:
        v = getattr(c, name)
        if v is None:
            continue
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        need = {"force_max": "a finite number of newtons > 0",
                "p_min": "a finite absolute pressure in Pa, >= -1e5",
                "saturation_max": "a finite number of seconds >= 0",
                "yaw_damping_min": "a damping ratio in (-1, 1)",
                "gain_margin_min": "a gain ratio > 1 (e.g. 2 for 6 dB)"}[name]
        if ok:
            ok = {"force_max": v > 0, "p_min": v >= -1e5, "saturation_max": v >= 0,
                  "yaw_damping_min": -1 < v < 1, "gain_margin_min": v > 1}[name]
        if not ok:
            raise ValueError(f"{where}.{name} = {v!r} is not allowed: must be {need} "
                             "(or absent: off)")
    return c


def _smooth_min(x, temperature):
    return -temperature * jax.scipy.special.logsumexp(-x / temperature)


def scaled_excess(name: str, value: float, limit: float) -> float:
    """How far the true ``value`` is beyond ``limit`` in the constraint's scaled units (module
    docstring; <= 0: within the limit; inf when the value is not finite)."""
    if not math.isfinite(value):
        return math.inf
    if name == "force_max":
        return (value - limit) / limit
    if name == "p_min":
        return (limit - value) / _PRESSURE_SCALE
    if name == "saturation_max":
        return (value - limit) / max(limit, 0.01)
    if name == "yaw_damping_min":
        return (limit - value) / _DAMPING_SCALE
    if name == "gain_margin_min":
        return math.log(limit / value) / math.log(2.0) if value > 0 else math.inf
    raise ValueError(f"constraint {name!r} is not one of {list(CONSTRAINT_NAMES)}")


def loop_values(p, controller, gains, damping: bool = True, margin: bool = True):
    """(yaw damping ratio, simultaneous gain margin) (2,) of ``controller`` with ``gains`` on the
    plant ``p``, linearised at home as a sampled-data loop (module docstring: the tuning-loop
    form, ``equilibrium=False``): the damping without the Coulomb friction (the moving legs'
    yaw mode), the margin with it (docs/analysis.md section 3's figure); differentiable in the
    gains. NaN where the analysis gives none (no oscillatory yaw pole in the band; unstable loop)
    or where not asked for (``damping`` / ``margin`` False)."""
    from ups3s_jax.analysis.frequency import gain_margin_from_parts, yaw_damping_from_closed
    from ups3s_jax.analysis.linearize import linearize_loop

    nan = jnp.asarray(jnp.nan, p.stroke.dtype)
    zeta, gm = nan, nan
    if damping:
        p_moving = p.replace(coulomb_friction=jnp.zeros_like(p.coulomb_friction))
        parts = linearize_loop(p_moving, controller, gains, equilibrium=False)
        zeta = yaw_damping_from_closed(parts.closed)
    if margin:
        gm = gain_margin_from_parts(linearize_loop(p, controller, gains, equilibrium=False))
    return jnp.stack([zeta, gm])


def constraint_values(traj, c: Constraints, loss_config, loop=None):
    """(g (k,) smooth scaled constraint values, feasible when <= 0; true (k,) the non-smooth
    quantities in their units: peak |F| N, min chamber pressure Pa, saturated time s, yaw damping
    ratio, gain margin), k = ``c.size``, in the order of ``c.active``. ``loop``: the (2,) of
    :func:`loop_values`, needed when ``c.needs_loop``."""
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
    if c.needs_loop:
        if loop is None:
            raise ValueError("constraint_values: the yaw-damping / gain-margin constraints need "
                             "loop = loop_values(p, controller, gains)")
        loop = jnp.asarray(loop, dtype)
    if c.yaw_damping_min is not None:
        zeta = loop[0]
        ok = jnp.isfinite(zeta)
        zeta_s = jnp.where(ok, zeta, jnp.ones_like(zeta))     # no ringing pole left: zeta 1
        g.append((c.yaw_damping_min - zeta_s) / _DAMPING_SCALE)
        true.append(zeta_s)
    if c.gain_margin_min is not None:
        gm = loop[1]
        ok = jnp.isfinite(gm) & (gm > 0)
        gm_s = jnp.where(ok, gm, jnp.ones_like(gm))           # unstable at k = 1: gm 1
        g.append(jnp.log(c.gain_margin_min / gm_s) / math.log(2.0))
        true.append(jnp.where(ok, gm, jnp.asarray(jnp.nan, dtype)))
    if not g:
        z = jnp.zeros((0,), dtype)
        return z, z
    return jnp.stack(g).astype(dtype), jax.lax.stop_gradient(jnp.stack(true).astype(dtype))


def constraint_report(c: Constraints, g, true, tolerance: float = 0.0) -> dict:
    """{name: {"limit", "value" (true, units), "g" (smooth, scaled), "unit", "satisfied"}} plus
    "feasible" (every true value within its limit, up to ``tolerance`` in the scaled units of
    the module docstring; None values: not finite) and "tolerance"."""
    out, ok_all = {}, True
    for i, name in enumerate(c.active):
        limit = float(getattr(c, name))
        value = float(true[i])
        gi = float(g[i])
        ok = math.isfinite(gi) and scaled_excess(name, value, limit) <= tolerance
        ok_all &= ok
        out[name] = {"limit": limit, "value": value if math.isfinite(value) else None,
                     "g": gi if math.isfinite(gi) else None, "unit": UNITS[name],
                     "satisfied": bool(ok)}
    out["feasible"] = bool(ok_all)
    out["tolerance"] = float(tolerance)
    return out
