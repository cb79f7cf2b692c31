"""A tuning problem: controller + free gains + reference + plant(s) + loss -> objective(theta, key).

The objective runs the closed loop (``ups3s_jax.rollout.run_from_rest``) from rest in static
equilibrium at the reference's first attitude, exactly as ``ups3s_jax.simulate`` does, and scores
it with :func:`tuning.loss.trajectory_loss`. The leg-space reference r = l(q_ref) - L_min is built
from the *nominal* parameters (what the controller knows; the sampled plant parameters do not
touch the geometry anyway).

Nominal tuning: one rollout on ``nominal``. Robust tuning (``n_plant_samples`` > 0): the key of
each call draws a fresh batch of plant samples (:func:`tuning.robust.sample_plants`), the rollouts
are vmapped over it and the per-sample losses are aggregated by ``risk``: "mean", "cvar" (the
mean of the worst ceil(cvar_alpha n) samples) or "geomean" (the geometric mean, exp of the mean
of the per-sample log losses: each sample's gradient weighed by 1 / its loss, so that a few hard
samples, whose loss is 10-40x the median's on the robust problem, do not set the direction alone;
docs/tuning.md, "(iv) robust") or "trimmed" (the mean without the worst floor(cvar_alpha n)
samples, at least one kept: an estimate of the mean below the (1 - cvar_alpha) quantile, the
objective whose optimum a 95th-percentile score rewards when a few per cent of the plants fall
into a far worse regime whatever the gains; docs/tuning.md, "(iv) robust"). Any diverged sample makes the aggregated loss NaN
(never averaged in; the optimiser skips the step and counts it).

Trusted rollouts only: a rollout that its solver's own accuracy diagnostic does not resolve
(``Trajectory.resolved`` false: a tick's local error estimate above the tolerance,
docs/model.md section 6), or whose lowest chamber pressure falls below ``trust_pressure``
(default ``ups3s_jax.rollout.UNRESOLVED_PRESSURE_PA`` = -10 kPa absolute, the test for solvers
without an estimate), may be mis-integrated by the fixed step. The tuner
must not learn from it - a robust tuner that found gains whose loss looks low *because* the
step mis-integrates a soft-oil sample would be optimising an artefact - so such a rollout is a
failure exactly like a diverged one: NaN loss, ``LossTerms.unresolved`` set, and in a batch the
whole batch is a failure (never averaged in, never dropped from the average: dropping would
reward gains that make hard samples unresolved). ``trust_pressure=None`` switches both tests off.

Constraints (``constraints``, tuning/constraints.py): the objective also returns the scaled
constraint values g (k,) (the worst over a batch of plants); ``al_objective`` is the augmented
Lagrangian that the methods minimise when constraints are on; ``gauss_newton`` returns
(L, J^T J, J^T r) of the residual form (tuning/loss.py ``trajectory_residuals``) with the
penalty's residuals appended, for Levenberg-Marquardt.

Gradients (``grad_mode``): "forward" (default) is forward-mode (``jax.jacfwd``, one JVP tangent
per free gain, batched); "reverse" is ``jax.grad`` through the scan with the rollout's
rematerialisation. Both are exact derivatives of the same loss. With a handful of free gains the
forward mode is the faster one on CPU, and it compiles several times faster (measured on this
project's 2-core machine, 0.3 s compound rollout, 6 gains: forward 0.34 s CPU per gradient and
~30 s CPU to compile; reverse ~1 s and > 70 s).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from ups3s_jax.control import Controller, get_controller
from ups3s_jax.params import Params, default_params, validate_params
from ups3s_jax.references import Reference, check_reference, paper_motion
from ups3s_jax.rollout import (UNRESOLVED_PRESSURE_PA, RolloutConfig, reference_samples,
                               run_from_rest)
from ups3s_jax.sensors import SensorConfig
from ups3s_jax.simulation import control_times

from .constraints import (LOWER_LIMITS, Constraints, check_constraints, constraint_values,
                          loop_values)
from .loss import (LossConfig, LossTerms, check_loss_config, trajectory_loss,
                   trajectory_residuals)
from .params import GainSpace
from .robust import PlantSampler, check_sampler, sample_plants

__all__ = ["TuningProblem", "make_problem", "aggregate_terms", "GRAD_MODES", "RISKS"]

GRAD_MODES = ("forward", "reverse", "auto")
AUTO_FORWARD_MAX = 16
RISKS = ("mean", "cvar", "geomean", "trimmed")


def aggregate_terms(losses, terms: LossTerms, risk: str = "mean", cvar_alpha: float = 0.25):
    """Per-sample (B,) losses and LossTerms -> (loss, LossTerms) of the batch: loss by ``risk``,
    the terms' means, the peaks' maxima, zc_mean's mean; NaN loss if any sample diverged."""
    diverged = jnp.any(terms.diverged)
    unresolved = jnp.any(terms.unresolved)
    if risk == "cvar":
        k = max(1, math.ceil(cvar_alpha * losses.shape[0]))
        agg = jnp.mean(jnp.sort(losses)[-k:])
    elif risk == "trimmed":
        n = losses.shape[0]
        k = min(int(math.floor(cvar_alpha * n)), n - 1)
        agg = jnp.mean(jnp.sort(losses)[:n - k])
    elif risk == "geomean":
        tiny = jnp.finfo(losses.dtype).tiny        # a loss of exactly 0 stays finite
        agg = jnp.exp(jnp.mean(jnp.log(jnp.maximum(losses, tiny))))
    else:
        agg = jnp.mean(losses)
    agg = jnp.where(diverged | unresolved, jnp.asarray(jnp.nan, losses.dtype), agg)
    m = jnp.mean
    out = LossTerms(agg, m(terms.track), m(terms.yaw), m(terms.yaw_rate), m(terms.peak),
                    m(terms.effort), m(terms.saturation), m(terms.force), m(terms.zc_mean),
                    jnp.max(terms.zc_peak), jnp.max(terms.yaw_peak),
                    jnp.sqrt(m(terms.yaw_rate_rms**2)), jnp.max(terms.force_peak), diverged,
                    jnp.min(terms.min_pressure), unresolved)
    return agg, out


@dataclasses.dataclass(frozen=True, eq=False)
class TuningProblem:
    """Everything the objective needs (see module docstring). Build with :func:`make_problem`.

    controller: Controller (built from nominal parameters); space: GainSpace; reference:
    Reference (N samples); nominal: Params; sensors: SensorConfig; config: RolloutConfig;
    loss_config: LossConfig; sampler: PlantSampler; n_plant_samples: 0 = nominal plant only;
    risk: "mean" | "cvar" | "geomean" | "trimmed"; cvar_alpha: fraction of worst samples that
    "cvar" averages and "trimmed" leaves out;
    grad_mode: "forward" | "reverse" | "auto" (forward up to ``AUTO_FORWARD_MAX`` free gains,
    reverse above); constraints: Constraints; trust_pressure: Pa or None (module docstring).
    """

    controller: Controller
    space: GainSpace
    reference: Reference
    nominal: Params
    sensors: SensorConfig
    config: RolloutConfig = RolloutConfig()
    loss_config: LossConfig = LossConfig()
    sampler: PlantSampler = PlantSampler()
    n_plant_samples: int = 0
    risk: str = "mean"
    cvar_alpha: float = 0.25
    grad_mode: str = "forward"
    constraints: Constraints = Constraints()
    trust_pressure: float | None = UNRESOLVED_PRESSURE_PA

    def __post_init__(self):
        if self.grad_mode not in GRAD_MODES:
            raise ValueError(f"grad_mode = {self.grad_mode!r} is not allowed: must be one of "
                             f"{list(GRAD_MODES)}")
        if self.risk not in RISKS:
            raise ValueError(f"risk = {self.risk!r} is not allowed: must be one of {list(RISKS)}")
        if not (isinstance(self.n_plant_samples, int) and self.n_plant_samples >= 0):
            raise ValueError(f"n_plant_samples = {self.n_plant_samples!r} is not allowed: must "
                             "be an integer >= 0")
        if not 0 < self.cvar_alpha <= 1:
            raise ValueError(f"cvar_alpha = {self.cvar_alpha!r} is not allowed: must be in "
                             "(0, 1]")
        check_loss_config(self.loss_config)
        check_sampler(self.sampler)
        check_constraints(self.constraints)
        refs = reference_samples(self.reference, self.nominal)
        object.__setattr__(self, "_refs", refs)

    # ------------------------------------------------------------------ pieces

    @property
    def horizon(self) -> float:
        return float(self.reference.t.shape[0] * self.config.dt)

    def gains(self, theta):
        return self.space.to_gains(theta)

    def with_config(self, config: RolloutConfig) -> "TuningProblem":
        """The same problem with another RolloutConfig (e.g. a finer step for a check)."""
        return dataclasses.replace(self, config=config)

    def rollout(self, theta, p: Params, key):
        """One closed loop with the gains of theta on the plant p (a Trajectory)."""
        return self.rollout_gains(self.space.to_gains(theta), p, key)

    def rollout_gains(self, gains, p: Params, key):
        """As :meth:`rollout` with a gains NamedTuple."""
        return run_from_rest(p, self.controller, gains, self._refs, key, self.sensors,
                             self.config)

    @property
    def effective_grad_mode(self) -> str:
        """"forward" or "reverse" ("auto" resolved by the number of free gains)."""
        if self.grad_mode == "auto":
            return "forward" if self.space.size <= AUTO_FORWARD_MAX else "reverse"
        return self.grad_mode

    def _trust(self, loss, terms: LossTerms, traj):
        if self.trust_pressure is None:
            return loss, terms
        # the rollout's own accuracy diagnostic (Trajectory.resolved) where its solver gives
        # one; the chamber-pressure test stays for solvers without an estimate
        unresolved = terms.min_pressure < self.trust_pressure
        if traj.resolved is not None:
            unresolved = unresolved | ~jnp.asarray(traj.resolved)
        loss = jnp.where(unresolved, jnp.asarray(jnp.nan, loss.dtype), loss)
        return loss, terms._replace(loss=loss, unresolved=unresolved)

    def plant_eval(self, theta, p: Params, key, residuals: bool = False):
        """(loss, LossTerms, g (k,), g_true (k,)) on one plant; with ``residuals`` the first
        entry is the residual vector (NaN where the rollout is not trusted)."""
        traj = self.rollout(theta, p, key)
        if residuals:
            r, terms = trajectory_residuals(traj, self.loss_config)
            _, terms = self._trust(terms.loss, terms, traj)
            r = jnp.where(terms.unresolved, jnp.asarray(jnp.nan, r.dtype), r)
            first = r
        else:
            loss, terms = trajectory_loss(traj, self.loss_config)
            first, terms = self._trust(loss, terms, traj)
        c = self.constraints
        loop = (loop_values(p, self.controller, self.space.to_gains(theta),
                            damping=c.yaw_damping_min is not None,
                            margin=c.gain_margin_min is not None)
                if c.needs_loop else None)
        g, g_true = constraint_values(traj, self.constraints, self.loss_config, loop)
        return first, terms, g, g_true

    def plant_loss(self, theta, p: Params, key):
        """(loss, LossTerms) on one plant."""
        loss, terms, _, _ = self.plant_eval(theta, p, key)
        return loss, terms

    def _batch(self, theta, plants: Params, key, residuals: bool = False):
        b = jax.tree.leaves(plants)[0].shape[0]
        keys = jax.random.split(key, b)
        first, terms, g, g_true = jax.vmap(
            lambda th, p, k: self.plant_eval(th, p, k, residuals),
            in_axes=(None, 0, 0))(theta, plants, keys)
        losses = terms.loss
        agg, out = aggregate_terms(losses, terms, self.risk, self.cvar_alpha)
        g_max = jnp.max(g, axis=0)
        gt_max = jnp.max(g_true, axis=0)
        for i, name in enumerate(self.constraints.active):
            if name in LOWER_LIMITS:          # the worst sample is the lowest value
                gt_max = gt_max.at[i].set(jnp.min(g_true[:, i]))
        if residuals:
            if self.risk != "mean":
                raise ValueError(f"risk = {self.risk!r} has no sum-of-squares form: "
                                 "Gauss-Newton needs risk 'mean'")
            r = first.reshape(-1) / jnp.sqrt(jnp.asarray(b, first.dtype))
            r = jnp.where(jnp.isnan(agg), jnp.asarray(jnp.nan, r.dtype), r)
            return r, out, g_max, gt_max
        return agg, out, g_max, gt_max

    def loss_on(self, theta, plants: Params, key):
        """(loss, LossTerms) aggregated over a fixed batch of plants (leading axis B)."""
        agg, out, _, _ = self._batch(theta, plants, key)
        return agg, out

    def evaluate(self, theta, key, residuals: bool = False):
        """(loss or residuals, LossTerms, g, g_true): nominal plant, or a fresh plant batch
        drawn from ``key``."""
        k_plants, k_noise = jax.random.split(key)
        if self.n_plant_samples == 0:
            return self.plant_eval(theta, self.nominal, k_noise, residuals)
        plants = sample_plants(k_plants, self.n_plant_samples, self.nominal, self.sampler)
        return self._batch(theta, plants, k_noise, residuals)

    def objective(self, theta, key):
        """(loss, LossTerms): nominal plant, or a fresh plant batch drawn from ``key``."""
        loss, terms, _, _ = self.evaluate(theta, key)
        return loss, terms

    def value_and_grad(self, theta, key):
        """(loss, grad (n,), LossTerms) by ``grad_mode``."""
        if self.effective_grad_mode == "forward":
            def f(th):
                loss, terms = self.objective(th, key)
                return loss, terms
            grad, terms = jax.jacfwd(f, has_aux=True)(theta)
            return terms.loss, grad, terms
        (loss, terms), grad = jax.value_and_grad(self.objective, has_aux=True)(theta, key)
        return loss, grad, terms

    # ------------------------------------------------------------------ augmented Lagrangian

    def al_objective(self, theta, key, lam, mu):
        """(L, (LossTerms, g, g_true)): the augmented Lagrangian of tuning/constraints.py with
        multipliers lam (k,) and penalty mu (); L = the loss when there are no constraints."""
        loss, terms, g, g_true = self.evaluate(theta, key)
        pen = jnp.sum(jnp.maximum(0.0, lam + mu * g) ** 2 - lam**2) / (2.0 * mu)
        return loss + pen, (terms, g, g_true)

    def al_value_and_grad(self, theta, key, lam, mu):
        """(L, grad (n,), (LossTerms, g, g_true)) of :meth:`al_objective` by ``grad_mode``."""
        if self.effective_grad_mode == "forward":
            def f(th):
                val, aux = self.al_objective(th, key, lam, mu)
                return val, (val, aux)
            grad, (val, aux) = jax.jacfwd(f, has_aux=True)(theta)
            return val, grad, aux
        (val, aux), grad = jax.value_and_grad(self.al_objective, has_aux=True)(theta, key, lam,
                                                                              mu)
        return val, grad, aux

    def al_residuals(self, theta, key, lam, mu):
        """(residuals (M + k,), (LossTerms, g, g_true)): the loss's residuals and the penalty's
        max(0, lam + mu g) / sqrt(2 mu), so that sum(r^2) - sum(lam^2) / (2 mu) = L."""
        r, terms, g, g_true = self.evaluate(theta, key, residuals=True)
        r_c = jnp.maximum(0.0, lam + mu * g) / jnp.sqrt(2.0 * mu)
        return jnp.concatenate([r, r_c]), (terms, g, g_true)

    def residual_jacobian(self, theta, key, lam, mu):
        """(L, J (M + k, n), r (M + k,), (LossTerms, g, g_true)): the residual form of
        :meth:`al_residuals` and its Jacobian J = d r / d theta by forward mode (``jax.jacfwd``:
        one tangent per free gain, batched). tuning/methods.py's Evaluator reduces it to
        J^T J and J^T r for the log, and keeps J for Gauss-Newton's Broyden updates."""
        def f(th):
            r, aux = self.al_residuals(th, key, lam, mu)
            return r, (r, aux)
        jac, (r, aux) = jax.jacfwd(f, has_aux=True)(theta)
        val = jnp.sum(r**2) - jnp.sum(lam**2) / (2.0 * mu)
        return val, jac, r, aux

    def gauss_newton(self, theta, key, lam, mu):
        """(L, J^T J (n, n), J^T r (n,), (LossTerms, g, g_true)): Gauss-Newton pieces of
        :meth:`residual_jacobian`, reduced in the program."""
        val, jac, r, aux = self.residual_jacobian(theta, key, lam, mu)
        return val, jac.T @ jac, jac.T @ r, aux

    # ------------------------------------------------------------------ compiled entries

    @functools.cached_property
    def loss_fn(self):
        """jit(objective): (theta, key) -> (loss, LossTerms). One forward rollout (or batch)."""
        return jax.jit(self.objective)

    @functools.cached_property
    def value_and_grad_fn(self):
        """jit(value_and_grad): (theta, key) -> (loss, grad, LossTerms)."""
        return jax.jit(self.value_and_grad)

    def fingerprint(self) -> dict:
        """JSON-able description (checkpoints refuse to resume a different problem)."""
        return {"controller": self.controller.name, "space": self.space.fingerprint(),
                "n_samples": int(self.reference.t.shape[0]),
                "t0": float(self.reference.t[0]),
                "reference_sum": float(jnp.sum(self.reference.q)),
                "sensors": [float(x) for x in self.sensors],
                "config": [self.config.dt, self.config.substeps, list(self.config.plant)],
                "loss": self.loss_config._asdict(),
                "sampler": [list(x) if isinstance(x, tuple) else x for x in self.sampler],
                "n_plant_samples": self.n_plant_samples, "risk": self.risk,
                "cvar_alpha": self.cvar_alpha, "grad_mode": self.grad_mode,
                "constraints": dataclasses.asdict(self.constraints),
                "trust_pressure": self.trust_pressure,
                "dtype": str(self.reference.t.dtype)}


def make_problem(controller: str | Controller = "compound", horizon: float = 5.0,
                 free=None, bounds=None, init=None, scales=None, bound_mode: str = "sigmoid",
                 gains=None, sensors: str | SensorConfig = "ideal", reference: Reference | None = None,
                 nominal: Params | None = None, config: RolloutConfig = RolloutConfig(),
                 loss: LossConfig = LossConfig(), sampler: PlantSampler = PlantSampler(),
                 n_plant_samples: int = 0, risk: str = "mean", cvar_alpha: float = 0.25,
                 grad_mode: str = "forward", space: GainSpace | None = None,
                 constraints: Constraints = Constraints(),
                 trust_pressure: float | None = UNRESOLVED_PRESSURE_PA) -> TuningProblem:
    """Build a :class:`TuningProblem`.

    Args:
      controller: a name ("pid", "joint", "compound") or a Controller.
      horizon: s, length of the paper-motion rollout (ignored when ``reference`` is given).
      free, bounds, init, scales, bound_mode: the :class:`GainSpace` (free=None: the controller's
        default free set).
      gains: the gains the fixed ones keep and the free ones start from (default hand-set).
      sensors: "ideal" (no noise: a deterministic, smooth loss), "prototype" (the paper's
        accuracies; the tuner draws a fresh noise key every step) or a SensorConfig.
      reference: a Reference (default ``paper_motion`` over ``horizon``).
      nominal: the nominal Params (default ``default_params()``).
      config, loss, sampler, n_plant_samples, risk, cvar_alpha, grad_mode, constraints,
        trust_pressure: see TuningProblem.
      space: a ready GainSpace (then free, bounds, init, scales, bound_mode, gains are unused).
    """
    nominal = default_params() if nominal is None else nominal
    validate_params(nominal)
    if isinstance(controller, str):
        controller = get_controller(controller, config.dt)
    if isinstance(sensors, str):
        if sensors not in ("ideal", "prototype"):
            raise ValueError(f"sensors = {sensors!r} is not allowed: must be 'ideal', "
                             "'prototype' or a SensorConfig")
        sensors = SensorConfig.ideal() if sensors == "ideal" else SensorConfig()
    if reference is None:
        reference = paper_motion(control_times(horizon, config.dt, nominal.stroke.dtype))
    check_reference(reference, nominal, dt=config.dt)
    if space is None:
        base = controller.default_gains() if gains is None else gains
        space = GainSpace(base, free, bounds, init, scales, bound_mode, controller.name)
    dtype = nominal.stroke.dtype
    sensors = SensorConfig(*(jnp.asarray(x, dtype) for x in sensors))
    return TuningProblem(controller, space, reference, nominal, sensors, config, loss, sampler,
                         n_plant_samples, risk, cvar_alpha, grad_mode, constraints,
                         trust_pressure)
