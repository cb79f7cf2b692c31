"""Compound impedance with a reference feedforward and a small learned residual: the rich
(65-parameter) controller family "compound_ff".

The compound law (:class:`~.impedance.CompoundImpedance`, Eq. 36-51) is a type-1 loop: at the
paper's v_min its command speed is constant, so the piston lags the reference by ~rdot / gain
(docs/tuning.md, "Hand-set gains"). This family adds, before the valve saturation (Eq. 43),

    u = sat(u_raw,compound + ff_gain * u_ff + u_mlp)

1. u_ff, the valve opening that moves each piston at the reference rate rdot while it pushes the
   force the nominal mechanism needs for the reference motion:
     F_ff = Q(q_ref, omega_ref, omegadot_ref)        Kane inverse dynamics (Eq. 9), nominal
                                                     model, omega = W(q) qdot (Eq. 7),
                                                     omegadot by a backward difference over dt
     u_ff = rdot sqrt(K_A / D), D = A1 Ps - F_ff (extending) or A2 Ps + F_ff (retracting)
   i.e. Eq. 37 (F = A1 Ps - K_A x2^2 / u^2) solved for u at x2 = rdot, the two directions
   blended by sigmoid(rdot / s_v) and D held above the Eq. 42 floor as in the inner law.
   ``ff_gain`` (3,) per leg scales it (1: the nominal model's opening).
2. u_mlp, a tanh network on the reference alone (what the controller knows ahead):
     x = (r / 0.1 m, rdot / 0.1 m/s, rddot / 1 m/s^2) for the 3 legs (9 inputs),
     u_mlp = ``out_scale`` (W2 tanh(W1 x + b1) + b2),  W1 (4, 9), b1 (4,), W2 (3, 4), b2 (3,)
   with rddot by a backward difference of rdot. It learns what the nominal feedforward misses
   (the valve and cylinder dynamics, the load's frequency content). Hand-set: W1 a fixed draw of
   N(0, 1/9) (so that the hidden units are not all alike), b1 = W2 = b2 = 0, so the hand-set
   controller is compound + feedforward exactly.

Free parameters for tuning (tuning/params.py ``DEFAULT_FREE["compound_ff"]``): the compound's 7
(K1, K2, k, h_v, v_min, K, C), ff_gain[0..2] and the 55 network weights: 65.
The network weights are dimensionless (unit "1"); the feedforward is causal (the reference
sample of this tick and the previous one, kept in the controller state).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..dynamics import inverse_dynamics
from ..kinematics import angular_velocity_map
from .base import gain_info, Measurement, ReferenceSample, validate_gains
from .impedance import (_INNER_INFO, _OUTER_INFO, CompoundImpedance, _cast_params, _smax,
                        _soft_clip, default_compound_gains)

__all__ = ["FeedforwardCompoundGains", "FeedforwardCompoundState", "FeedforwardCompound",
           "HIDDEN", "N_INPUTS", "default_feedforward_gains"]

HIDDEN = 4
N_INPUTS = 9
_INPUT_SCALE = (0.1, 0.1, 1.0)         # m, m/s, m/s^2 (r, rdot, rddot)

_FF_INFO = {
    "ff_gain": gain_info("1", shapes=((), (3,)), low=0.0,
                         description="scale of the inverse-dynamics valve feedforward per leg"),
    "W1": gain_info("1", shapes=((HIDDEN, N_INPUTS),), description="residual network, input "
                    "weights (normalised r, rdot, rddot of the 3 legs)"),
    "b1": gain_info("1", shapes=((HIDDEN,),), description="residual network, hidden biases"),
    "W2": gain_info("1", shapes=((3, HIDDEN),), description="residual network, output weights "
                    "(x out_scale valve input)"),
    "b2": gain_info("1", shapes=((3,),), description="residual network, output biases "
                    "(x out_scale valve input)"),
}


class FeedforwardCompoundGains(NamedTuple):
    """:class:`~.impedance.CompoundImpedanceGains` plus the feedforward gain and the residual
    network's weights (module docstring); ``fields_info`` describes each field."""

    K1: Any
    F_m: Any
    K2: Any
    k: Any
    h_v: Any
    F_Lmax: Any
    v_min: Any
    v_max: Any
    K: Any
    C: Any
    ff_gain: Any
    W1: Any
    b1: Any
    W2: Any
    b2: Any

    fields_info = {**_INNER_INFO, **_OUTER_INFO, **_FF_INFO}


class FeedforwardCompoundState(NamedTuple):
    compound: Any          # CompoundImpedanceState
    omega_ref: Any         # (3,) rad/s, reference angular velocity of the previous tick
    rdot_ref: Any          # (3,) m/s, reference leg rate of the previous tick


def default_feedforward_gains(nominal=None) -> FeedforwardCompoundGains:
    """Hand-set: the compound's hand-set gains, ff_gain = 1 per leg, W1 a fixed N(0, 1/9) draw,
    the other weights 0 (the network's output is then 0)."""
    base = default_compound_gains(nominal)._asdict()
    w1 = np.random.default_rng(20261216).normal(0.0, 1.0 / 3.0, (HIDDEN, N_INPUTS))
    f = jnp.result_type(float)
    return FeedforwardCompoundGains(**base, ff_gain=jnp.ones(3, f), W1=jnp.asarray(w1, f),
                                    b1=jnp.zeros(HIDDEN, f), W2=jnp.zeros((3, HIDDEN), f),
                                    b2=jnp.zeros(3, f))


@dataclasses.dataclass(frozen=True)
class FeedforwardCompound(CompoundImpedance):
    """Compound impedance + inverse-dynamics feedforward + residual network (module docstring).

    Fields as :class:`~.impedance.CompoundImpedance`, and out_scale: valve input per unit of the
    network's output (default 0.05). Named "compound_ff".
    """

    out_scale: float = 0.05

    family: ClassVar[str] = "compound_ff"
    gains_type: ClassVar[type] = FeedforwardCompoundGains

    @property
    def name(self) -> str:
        return (self.family + ("_tanh" if self.spring == "tanh" else "")
                + ("_mlp" if self.estimator == "mlp" else ""))

    def default_gains(self) -> FeedforwardCompoundGains:
        return validate_gains(default_feedforward_gains(self.nominal_model),
                              f"hand-set gains of {self.name!r}")

    def _omega_ref(self, ref: ReferenceSample):
        return angular_velocity_map(ref.q) @ ref.qdot

    def init(self, measurement: Measurement, ref: ReferenceSample, g):
        return FeedforwardCompoundState(super().init(measurement, ref, g), self._omega_ref(ref),
                                        jnp.asarray(ref.velocity))

    def feedforward(self, ref: ReferenceSample, omegadot, rddot, g):
        """(u_ff (3,), u_mlp (3,)) valve inputs of the feedforward and the network."""
        nom = self.nominal_model
        rdot = ref.velocity
        dtype = rdot.dtype
        p = _cast_params(nom.params, dtype)
        force = inverse_dynamics(ref.q, self._omega_ref(ref), omegadot, p)
        a1, a2, ps, k_a = (jnp.asarray(c, dtype) for c in (nom.A1, nom.A2, nom.Ps, nom.K_A))
        floor_p = self.denominator_floor * a1 * ps
        floor_m = self.denominator_floor * a2 * ps
        d_plus = _smax(a1 * ps - force, floor_p, floor_p)
        d_minus = _smax(a2 * ps + force, floor_m, floor_m)
        w = jax.nn.sigmoid(rdot / self.speed_smoothing)
        u_ff = rdot * (w * jnp.sqrt(k_a / d_plus) + (1.0 - w) * jnp.sqrt(k_a / d_minus))
        x = jnp.concatenate([ref.displacement / _INPUT_SCALE[0], rdot / _INPUT_SCALE[1],
                             rddot / _INPUT_SCALE[2]])
        hidden = jnp.tanh(g.W1 @ x + g.b1)
        u_mlp = self.out_scale * (g.W2 @ hidden + g.b2)
        return g.ff_gain * u_ff, u_mlp

    def step(self, state: FeedforwardCompoundState, measurement: Measurement,
             ref: ReferenceSample, g):
        compound, terms = self.law_terms(state.compound, measurement, ref, g)
        omega = self._omega_ref(ref)
        omegadot = (omega - state.omega_ref) / self.dt
        rddot = (ref.velocity - state.rdot_ref) / self.dt
        u_ff, u_mlp = self.feedforward(ref, omegadot, rddot, g)
        dtype = terms.u_raw.dtype
        u = _soft_clip(terms.u_raw + u_ff + u_mlp, jnp.asarray(1.0, dtype),
                       jnp.asarray(self.saturation_smoothing, dtype))
        return FeedforwardCompoundState(compound, omega, jnp.asarray(ref.velocity)), u
