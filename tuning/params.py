"""Parameterisation of the free gains: a flat vector theta <-> the controller's gains NamedTuple.

Which gains are free is a list of names of the gains NamedTuple's fields (``PIDGains``: kp, ki,
kd; impedance: K1 or F_m, K2, k, h_v, F_Lmax, v_min, v_max, K, C). A vector-valued field (K, C are
(3,) per roll, pitch, yaw) can be freed two ways:

- ``"K"``: one *tied* scale for the whole vector, K = K0 * (s / max|K0|), so zero entries of the
  hand-set K0 (the yaw entries of K, C) stay zero and the ratios between axes are kept; theta
  holds s (the largest entry);
- ``"K[0]"``, ``"K[1]"``, ...: one entry each, independently.

Transform of each free entry (theta is unconstrained unless bounds are given):

- positive gains (every field whose description, the gains type's ``fields_info``, has a lower
  bound; the others, e.g. h_v and network weights, are signed): log space, g = exp(theta). A hand-set value of 0 (kd of the PID, F_Lmax, the yaw entries of K and C) has
  no logarithm: give a positive start value in ``init`` or leave it fixed.
- signed gains (h_v, network weights): linear, g = scale * theta, with ``scale`` = the RMS of the
  field's hand-set entries (|h_v0| = 2.5e-3 m for the compound controller) unless given, so that
  a step of 0.05 in theta is a 5 % change for every entry alike (Adam's steps are about the
  learning rate per coordinate, whatever the units); a field whose hand-set entries are all 0
  takes 1 if dimensionless (unit "1"), else 1e-3.
- box bounds (lo, hi), in gain units, optional per name:
  ``bound_mode="sigmoid"`` (default): g = exp(log lo + (log hi - log lo) sigmoid(theta)) for
  positive gains, g = lo + (hi - lo) sigmoid(theta) for signed ones; smooth, never leaves the box;
  ``bound_mode="clip"``: the unbounded transform with theta projected onto the box after every
  optimiser step (``project``) and clipped inside ``to_gains``.

Every error is a ``ValueError`` naming the field, the value and what is allowed.
"""

from __future__ import annotations

import math
import re
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SIGNED_GAINS", "DEFAULT_FREE", "BOUND_FACTOR", "GainEntry", "GainSpace",
           "default_free", "hand_set_bounds"]

SIGNED_GAINS = ("h_v",)

# factor of the default box around a positive gain's hand-set value (hand_set_bounds)
BOUND_FACTOR = 10.0

# Default free sets (tuning the compound controller on the paper motion). v_max is left out: the
# paper motion never asks for a leg speed above v_min (model.md 9), so its gradient is zero there.
# F_Lmax and the yaw entries of K and C are 0 by hand (no logarithm): free them with an init.
def _feedforward_free():
    from ups3s_jax.control.feedforward import HIDDEN, N_INPUTS

    sizes = {"W1": HIDDEN * N_INPUTS, "b1": HIDDEN, "W2": 3 * HIDDEN, "b2": 3}
    return (("K1", "K2", "k", "h_v", "v_min", "K", "C", "ff_gain[0]", "ff_gain[1]",
             "ff_gain[2]") + tuple(f"{f}[{i}]" for f, n in sizes.items() for i in range(n)))


DEFAULT_FREE = {
    "pid": ("kp", "ki"),
    "joint": ("K1", "K2", "k", "h_v", "v_min"),
    "joint_tanh": ("F_m", "K2", "k", "h_v", "v_min"),
    "compound": ("K1", "K2", "k", "h_v", "v_min", "K", "C"),
    "compound_tanh": ("F_m", "K2", "k", "h_v", "v_min", "K", "C"),
    # the rich family (ups3s_jax/control/feedforward.py): the compound's 7, the per-leg
    # feedforward gains and every weight of the residual network, 65 in all
    "compound_ff": _feedforward_free(),
}

_INDEXED = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\[(\d+)\]$")
_BOUND_MODES = ("sigmoid", "clip")


def default_free(controller_name: str) -> tuple[str, ...]:
    """The default free gains of a controller (by its ``Controller.name``)."""
    base = controller_name.replace("_mlp", "")
    if base not in DEFAULT_FREE:
        raise ValueError(f"controller = {controller_name!r} has no default free gains: must be "
                         f"one of {sorted(DEFAULT_FREE)} or give the free names explicitly")
    return DEFAULT_FREE[base]


def hand_set_bounds(start: dict, factor: float = BOUND_FACTOR, bounds: dict | None = None) -> dict:
    """``bounds`` (copied) plus the box [v / factor, v x factor] for every name of ``start``
    ({name: start value in gain units}, e.g. :meth:`GainSpace.positive_start`) whose value v is
    > 0 and that has no bound yet. This is the one rule for bounding positive gains around their
    hand-set values: ``ups3s tune``'s yaw default (tuning/config.py ``yaw_settings``) and the
    methods benchmark (tuning/compare.py) use it. Why: unbounded log-space gains can run to 0
    (measured: K2, C and K1 to 1e-300..1e-17 on the 2 s compound, robust and 65-parameter
    problems), a degenerate controller that a gains file refuses. Signed gains (h_v, network
    weights) have no degenerate value and are left alone."""
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 1):
        raise ValueError(f"bound factor = {factor!r} is not allowed: must be a number > 1")
    out = dict(bounds or {})
    for name, v in start.items():
        if name not in out and v > 0:
            out[name] = (v / factor, v * factor)
    return out


class GainEntry(NamedTuple):
    """One coordinate of theta (static description).

    name: as given ("K1", "K", "K[0]"); field: the gains field; index: element index or None;
    tied: a vector field scaled as a whole; kind: "log" or "linear"; lo, hi: bounds in gain units
    or None; scale: gain units per unit theta (linear entries; 1 for log ones); direction: the
    hand-set vector divided by its largest |entry| (tied entries) or None.
    """

    name: str
    field: str
    index: int | None
    tied: bool
    kind: str
    lo: float | None
    hi: float | None
    scale: float
    direction: tuple | None


def _floats(value) -> np.ndarray:
    return np.asarray(jax.device_get(value), dtype=float)


class GainSpace:
    """Map between the free gains and an unconstrained vector theta (n,) (see module docstring).

    Args:
      default_gains: the controller's gains NamedTuple (``controller.default_gains()``); the gains
        that are not free keep these values.
      free: names of the free gains (fields, "K" tied, "K[i]" element); None: ``DEFAULT_FREE`` of
        ``controller_name``.
      bounds: {name: (lo, hi)} in gain units (names from ``free``).
      init: {name: value} start values replacing the hand-set ones (a free name's value; for a
        tied vector, its largest entry, or a full vector).
      scales: {name: scale} for signed entries (gain units per unit theta).
      bound_mode: "sigmoid" or "clip".
      controller_name: used for the default free set and in messages.
    """

    def __init__(self, default_gains, free: Sequence[str] | None = None,
                 bounds: dict | None = None, init: dict | None = None,
                 scales: dict | None = None, bound_mode: str = "sigmoid",
                 controller_name: str = ""):
        if not hasattr(default_gains, "_fields"):
            raise ValueError(f"default_gains = {default_gains!r} is not allowed: must be a gains "
                             "NamedTuple (controller.default_gains())")
        if bound_mode not in _BOUND_MODES:
            raise ValueError(f"bound_mode = {bound_mode!r} is not allowed: must be one of "
                             f"{list(_BOUND_MODES)}")
        self.controller_name = controller_name
        self.bound_mode = bound_mode
        fields = tuple(default_gains._fields)
        hand = {f: _floats(getattr(default_gains, f)) for f in fields}
        info = getattr(type(default_gains), "fields_info", None) or {}
        signed = {f for f in fields
                  if f in SIGNED_GAINS or (f in info and info[f].allowed.low == -math.inf)}
        free = tuple(default_free(controller_name) if free is None else free)
        bounds = dict(bounds or {})
        init = dict(init or {})
        scales = dict(scales or {})
        allowed = self.allowed_names(default_gains)
        if len(free) == 0:
            raise ValueError(f"free = {list(free)} is not allowed: must name at least one of "
                             f"{allowed}")
        if isinstance(free, str):
            free = (free,)
        seen = set()
        for name in free:
            if not isinstance(name, str) or name not in allowed:
                raise ValueError(f"free gain {name!r} is not allowed for controller "
                                 f"{controller_name or type(default_gains).__name__!r}: must be "
                                 f"one of {allowed}")
            if name in seen:
                raise ValueError(f"free gain {name!r} is given twice: each name at most once")
            seen.add(name)
        for what, table in (("bounds", bounds), ("init", init), ("scales", scales)):
            for name in table:
                if name not in free:
                    raise ValueError(f"{what}[{name!r}] is not allowed: {name!r} is not a free "
                                     f"gain; free gains: {list(free)}")
        # an element and its whole vector cannot both be free
        for name in free:
            m = _INDEXED.match(name)
            if m and m.group(1) in free:
                raise ValueError(f"free gain {name!r} is not allowed together with "
                                 f"{m.group(1)!r} (the tied vector already moves it)")

        start = {f: hand[f].copy() for f in fields}
        entries, theta0 = [], []
        for name in free:
            m = _INDEXED.match(name)
            field, index = (m.group(1), int(m.group(2))) if m else (name, None)
            value = hand[field]
            kind = "linear" if field in signed else "log"
            tied = index is None and value.ndim > 0
            if index is not None and index >= value.size:
                raise ValueError(f"free gain {name!r} is not allowed: {field} has {value.size} "
                                 f"entries (indices 0..{value.size - 1})")
            # start value of this entry (a tied vector: its largest |entry|)
            if name in init:
                v0 = _floats(init[name])
                if tied and v0.ndim > 0:
                    if v0.shape != value.shape:
                        raise ValueError(f"init[{name!r}] = {v0.tolist()} is not allowed: must be "
                                         f"a number or a vector of shape {value.shape}")
                    value = v0
                    v0 = np.max(np.abs(v0))
                elif v0.ndim > 0:
                    raise ValueError(f"init[{name!r}] = {v0.tolist()} is not allowed: must be a "
                                     "number")
                if not np.isfinite(v0):
                    raise ValueError(f"init[{name!r}] = {float(v0)} is not allowed: must be "
                                     "finite")
                v0 = float(v0)
            elif tied:
                v0 = float(np.max(np.abs(value)))
            elif index is not None:
                v0 = float(value.flat[index])
            else:
                v0 = float(value)
            direction = None
            if tied:
                ref = float(np.max(np.abs(value)))
                if ref == 0.0:
                    raise ValueError(f"free gain {name!r} = {value.tolist()} is not allowed as a "
                                     f"tied vector: all entries are 0; free entries "
                                     f"{name}[i] with a positive init instead")
                direction = tuple((value / ref).tolist())
            if kind == "log" and v0 <= 0:
                raise ValueError(f"free gain {name} = {v0} is not allowed as a start value: a "
                                 f"log-space gain must start > 0 (give init[{name!r}] > 0, or "
                                 f"leave it fixed)")
            # bounds
            lo = hi = None
            if name in bounds:
                b = bounds[name]
                try:
                    lo, hi = (float(x) for x in b)
                except (TypeError, ValueError):
                    raise ValueError(f"bounds[{name!r}] = {b!r} is not allowed: must be a pair "
                                     "(lo, hi) of numbers") from None
                need = "0 < lo < hi (log-space gain)" if kind == "log" else "lo < hi"
                if (not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi
                        or (kind == "log" and lo <= 0)):
                    raise ValueError(f"bounds[{name!r}] = ({lo}, {hi}) is not allowed: must be "
                                     f"finite with {need}")
                if not lo <= v0 <= hi:
                    raise ValueError(f"free gain {name} = {v0} is not allowed: outside its "
                                     f"bounds ({lo}, {hi}); give init[{name!r}] inside them")
            # scale of a signed entry
            scale = 1.0
            if kind == "linear":
                if name in scales:
                    scale = float(scales[name])
                    if not (math.isfinite(scale) and scale > 0):
                        raise ValueError(f"scales[{name!r}] = {scales[name]!r} is not allowed: "
                                         "must be a finite number > 0")
                else:
                    rms = float(np.sqrt(np.mean(hand[field] ** 2)))
                    dimensionless = field in info and info[field].unit == "1"
                    scale = rms if rms > 0 else (1.0 if dimensionless else 1e-3)
            elif name in scales:
                raise ValueError(f"scales[{name!r}] is not allowed: {name} is a log-space gain "
                                 f"(scales apply to the signed gains {list(SIGNED_GAINS)})")
            entry = GainEntry(name, field, index, tied, kind, lo, hi, scale, direction)
            entries.append(entry)
            theta0.append(self._inverse(entry, v0))
            if tied:
                start[field] = np.asarray(direction) * v0
            elif index is not None:
                start[field] = np.array(start[field], dtype=float)
                start[field].flat[index] = v0
            else:
                start[field] = np.asarray(v0)
        self.entries: tuple[GainEntry, ...] = tuple(entries)
        self.fields = fields
        self._default = default_gains
        self._gains_type = type(default_gains)
        self._dtypes = {f: jnp.asarray(getattr(default_gains, f)).dtype for f in fields}
        self._fixed = {f: np.asarray(start[f]) for f in fields}
        self.theta0 = np.asarray(theta0, dtype=float)

    # ------------------------------------------------------------------ description

    @staticmethod
    def allowed_names(default_gains) -> list[str]:
        """Field names plus "field[i]" for the vector-valued fields."""
        names = []
        for f in default_gains._fields:
            names.append(f)
            a = np.asarray(jax.device_get(getattr(default_gains, f)))
            names += [f"{f}[{i}]" for i in range(a.size)] if a.ndim > 0 else []
        return names

    @property
    def size(self) -> int:
        return len(self.entries)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.entries]

    def describe(self, theta) -> dict:
        """{name: value in gain units} of theta (n,) (a tied vector: its largest entry)."""
        theta = np.asarray(theta, dtype=float)
        return {e.name: float(self._forward_np(e, t)) for e, t in zip(self.entries, theta)}

    def positive_start(self) -> dict:
        """{name: start value in gain units} of the log-space (positive) entries."""
        d = self.describe(self.theta0)
        return {e.name: d[e.name] for e in self.entries if e.kind == "log"}

    def fingerprint(self) -> dict:
        """JSON-able static description (checkpoints refuse a mismatch)."""
        return {"controller": self.controller_name, "bound_mode": self.bound_mode,
                "entries": [[e.name, e.kind, e.lo, e.hi, e.scale] for e in self.entries],
                "theta0": self.theta0.tolist()}

    # ------------------------------------------------------------------ transforms

    def _inverse(self, e: GainEntry, v: float) -> float:
        if e.lo is not None and self.bound_mode == "sigmoid":
            if e.kind == "log":
                frac = (math.log(v) - math.log(e.lo)) / (math.log(e.hi) - math.log(e.lo))
            else:
                frac = (v - e.lo) / (e.hi - e.lo)
            frac = min(max(frac, 1e-9), 1 - 1e-9)
            return math.log(frac / (1 - frac))
        return math.log(v) if e.kind == "log" else v / e.scale

    def _forward(self, e: GainEntry, t):
        if e.lo is not None and self.bound_mode == "sigmoid":
            s = jax.nn.sigmoid(t)
            if e.kind == "log":
                g = jnp.exp(math.log(e.lo) + (math.log(e.hi) - math.log(e.lo)) * s)
            else:
                g = e.lo + (e.hi - e.lo) * s
            return jnp.clip(g, e.lo, e.hi)   # removes round-off only (value inside the box)
        if e.lo is not None:  # clip mode
            t = jnp.clip(t, *self._theta_box(e))
        return jnp.exp(t) if e.kind == "log" else e.scale * t

    def _forward_np(self, e: GainEntry, t: float) -> float:
        return float(np.asarray(self._forward(e, jnp.asarray(t))))

    def _theta_box(self, e: GainEntry):
        if e.kind == "log":
            return math.log(e.lo), math.log(e.hi)
        return e.lo / e.scale, e.hi / e.scale

    def to_gains(self, theta):
        """theta (n,) -> the gains NamedTuple (jnp leaves, traceable, differentiable)."""
        values = {f: jnp.asarray(self._fixed[f], self._dtypes[f]) for f in self.fields}
        for i, e in enumerate(self.entries):
            g = self._forward(e, theta[i])
            dtype = self._dtypes[e.field]
            if e.tied:
                values[e.field] = (jnp.asarray(e.direction, dtype) * g).astype(dtype)
            elif e.index is not None:
                v = values[e.field]
                values[e.field] = v.reshape(-1).at[e.index].set(g.astype(dtype)).reshape(v.shape)
            else:
                values[e.field] = jnp.asarray(g, dtype)
        return self._gains_type(**values)

    def from_gains(self, gains) -> np.ndarray:
        """Gains NamedTuple -> theta (n,) (numpy; raises ValueError where a value has no
        theta: a non-positive log gain, a value outside the bounds)."""
        out = []
        for e in self.entries:
            v = _floats(getattr(gains, e.field))
            if e.tied:
                v = float(np.max(np.abs(v)))
            elif e.index is not None:
                v = float(v.flat[e.index])
            else:
                v = float(v)
            if e.kind == "log" and v <= 0:
                raise ValueError(f"gain {e.name} = {v} is not allowed: a log-space gain must be "
                                 "> 0")
            if e.lo is not None and not e.lo <= v <= e.hi:
                raise ValueError(f"gain {e.name} = {v} is not allowed: outside its bounds "
                                 f"({e.lo}, {e.hi})")
            out.append(self._inverse(e, v))
        return np.asarray(out, dtype=float)

    def project(self, theta):
        """Projection onto the box (clip mode; identity for sigmoid bounds and unbounded
        entries). theta (..., n)."""
        if self.bound_mode != "clip" or all(e.lo is None for e in self.entries):
            return theta
        lo = np.array([self._theta_box(e)[0] if e.lo is not None else -np.inf
                       for e in self.entries])
        hi = np.array([self._theta_box(e)[1] if e.lo is not None else np.inf
                       for e in self.entries])
        return jnp.clip(theta, jnp.asarray(lo, theta.dtype), jnp.asarray(hi, theta.dtype))

    def perturb(self, key, n_starts: int, sigma: float = 0.3, include_center: bool = True,
                center=None):
        """Multi-start: (n_starts, n) thetas drawn around ``center`` (default theta0, the hand-set
        gains) as center + sigma * N(0, 1) in theta space (log space for positive gains: sigma =
        0.3 is a factor of e^0.3 = 1.35 per standard deviation; for signed entries a fraction
        sigma of their scale; for sigmoid-bounded entries in logit space). Row 0 is the center
        itself when ``include_center``. Clip-bounded entries are projected onto their box."""
        if n_starts < 1:
            raise ValueError(f"n_starts = {n_starts!r} is not allowed: must be an integer >= 1")
        if not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma = {sigma!r} is not allowed: must be a finite number >= 0")
        c = jnp.asarray(self.theta0 if center is None else center)
        noise = sigma * jax.random.normal(key, (n_starts, self.size), c.dtype)
        if include_center:
            noise = noise.at[0].set(0.0)
        return self.project(c[None, :] + noise)

    def __repr__(self):
        return (f"GainSpace({self.controller_name!r}, free={self.names}, "
                f"bound_mode={self.bound_mode!r})")
