"""A tuning problem: controller + free gains + reference + plant(s) + loss -> objective(theta, key).

The objective runs the closed loop (``ups3s_jax.rollout.run_from_rest``) from rest in static
equilibrium at the reference's first attitude, exactly as ``ups3s_jax.simulate`` does, and scores
it with :func:`tuning.loss.trajectory_loss`. The leg-space reference r = l(q_ref) - L_min is built
from the *nominal* parameters (what the controller knows; the sampled plant parameters do not
touch the geometry anyway).

Nominal tuning: one rollout on ``nominal``. Robust tuning (``n_plant_samples`` > 0): the key of
each call draws a fresh batch of plant samples (:func:`tuning.robust.sample_plants`), the rollouts
are vmapped over it and the per-sample losses are aggregated by ``risk``: "mean", or "cvar" (the
mean of the worst ceil(cvar_alpha n) samples). Any diverged sample makes the aggregated loss NaN
(never averaged in; the optimiser skips the step and counts it).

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
from ups3s_jax.rollout import RolloutConfig, reference_samples, run_from_rest
from ups3s_jax.sensors import SensorConfig
from ups3s_jax.simulation import control_times

from .loss import LossConfig, LossTerms, check_loss_config, trajectory_loss
from .params import GainSpace
from .robust import PlantSampler, check_sampler, sample_plants

__all__ = ["TuningProblem", "make_problem", "aggregate_terms", "GRAD_MODES", "RISKS"]

GRAD_MODES = ("forward", "reverse")
RISKS = ("mean", "cvar")


def aggregate_terms(losses, terms: LossTerms, risk: str = "mean", cvar_alpha: float = 0.25):
    """Per-sample (B,) losses and LossTerms -> (loss, LossTerms) of the batch: loss by ``risk``,
    the terms' means, the peaks' maxima, zc_mean's mean; NaN loss if any sample diverged."""
    diverged = jnp.any(terms.diverged)
    if risk == "cvar":
        k = max(1, math.ceil(cvar_alpha * losses.shape[0]))
        agg = jnp.mean(jnp.sort(losses)[-k:])
    else:
        agg = jnp.mean(losses)
    agg = jnp.where(diverged, jnp.asarray(jnp.nan, losses.dtype), agg)
    m = jnp.mean
    out = LossTerms(agg, m(terms.track), m(terms.yaw), m(terms.yaw_rate), m(terms.peak),
                    m(terms.effort), m(terms.saturation), m(terms.force), m(terms.zc_mean),
                    jnp.max(terms.zc_peak), jnp.max(terms.yaw_peak),
                    jnp.sqrt(m(terms.yaw_rate_rms**2)), jnp.max(terms.force_peak), diverged)
    return agg, out


@dataclasses.dataclass(frozen=True, eq=False)
class TuningProblem:
    """Everything the objective needs (see module docstring). Build with :func:`make_problem`.

    controller: Controller (built from nominal parameters); space: GainSpace; reference:
    Reference (N samples); nominal: Params; sensors: SensorConfig; config: RolloutConfig;
    loss_config: LossConfig; sampler: PlantSampler; n_plant_samples: 0 = nominal plant only;
    risk: "mean" | "cvar"; cvar_alpha: fraction of worst samples for "cvar"; grad_mode:
    "forward" | "reverse".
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

    def plant_loss(self, theta, p: Params, key):
        """(loss, LossTerms) on one plant."""
        return trajectory_loss(self.rollout(theta, p, key), self.loss_config)

    def loss_on(self, theta, plants: Params, key):
        """(loss, LossTerms) aggregated over a fixed batch of plants (leading axis B)."""
        b = jax.tree.leaves(plants)[0].shape[0]
        keys = jax.random.split(key, b)
        losses, terms = jax.vmap(self.plant_loss, in_axes=(None, 0, 0))(theta, plants, keys)
        return aggregate_terms(losses, terms, self.risk, self.cvar_alpha)

    def objective(self, theta, key):
        """(loss, LossTerms): nominal plant, or a fresh plant batch drawn from ``key``."""
        k_plants, k_noise = jax.random.split(key)
        if self.n_plant_samples == 0:
            return self.plant_loss(theta, self.nominal, k_noise)
        plants = sample_plants(k_plants, self.n_plant_samples, self.nominal, self.sampler)
        return self.loss_on(theta, plants, k_noise)

    def value_and_grad(self, theta, key):
        """(loss, grad (n,), LossTerms) by ``grad_mode``."""
        if self.grad_mode == "forward":
            def f(th):
                loss, terms = self.objective(th, key)
                return loss, terms
            grad, terms = jax.jacfwd(f, has_aux=True)(theta)
            return terms.loss, grad, terms
        (loss, terms), grad = jax.value_and_grad(self.objective, has_aux=True)(theta, key)
        return loss, grad, terms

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
                "dtype": str(self.reference.t.dtype)}


def make_problem(controller: str | Controller = "compound", horizon: float = 5.0,
                 free=None, bounds=None, init=None, scales=None, bound_mode: str = "sigmoid",
                 gains=None, sensors: str | SensorConfig = "ideal", reference: Reference | None = None,
                 nominal: Params | None = None, config: RolloutConfig = RolloutConfig(),
                 loss: LossConfig = LossConfig(), sampler: PlantSampler = PlantSampler(),
                 n_plant_samples: int = 0, risk: str = "mean", cvar_alpha: float = 0.25,
                 grad_mode: str = "forward", space: GainSpace | None = None) -> TuningProblem:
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
      config, loss, sampler, n_plant_samples, risk, cvar_alpha, grad_mode: see TuningProblem.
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
                         n_plant_samples, risk, cvar_alpha, grad_mode)
